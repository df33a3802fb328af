"""The runtime's speed, side by side in one run: the lock-step limit and how near processes get.

Measured in this one run on this machine (a benchmark, not a test):

* ``rtt_per_s``: Zenoh round trips per second between two processes
  (callback + condition receive, :mod:`bench_bus`);
* ``plant_step_us`` / ``agent_step_us``: the median compute of one
  ``PlantLoop.step`` and of the slowest agent's ``AgentLoop.tick`` (paper
  scenario, in process);
* ``limit_ticks_per_s``: lock-step's physical limit, ``1 / (round trip +
  plant step + slowest agent step)``: a tick needs one round trip and both
  computes, one after the other;
* ``processes_ticks_per_s``: the paper scenario as processes (plant + 3
  agents over Zenoh), its tick loop timed from the plant's own per-tick trace
  (start-up and teardown not counted), and ``ratio_to_limit``;
* ``digest_equal``: its final state equals the in-process run's bit for bit;
* ``inprocess_rtf``: the in-process real-time factor per motion controller;
* ``startup_s``: ``formation run paper --mode inprocess --no-record`` as a
  command, minus the simulation it reports (imports, set-up, summary, figures);
* ``recorded_ratio``: a recorded in-process run's wall time over an
  unrecorded one's (interleaved repetitions, medians), 20 s of the paper; and
  ``recorded_ratio_whole_run`` (beyond the contract): the same for the scenario's whole run;
* ``rss_mb``: peak resident memory (VmHWM) of the launcher, plant, agents and
  recorder of ``formation run paper`` (processes, recorded) as a command;
* ``scaling``: cost per tick against team size N in process and as processes
  (a generated grid team, no obstacles, the distance-limited graph), also
  drawn as a PNG (``--plot``).

Run: ``.venv/bin/python benchmarks/bench_runtime.py [--duration S] [--json PATH]``.
``--json`` writes the keys above (the contract of issue 10) and ``code``: the sources or
their mypyc build (``python3 dev.py compile``, :mod:`formation.compiled`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_bus import _pair, measure

from formation import compiled
from formation.inprocess import Team, run_inprocess
from formation.launcher import LaunchOptions, run_processes, scenario_args
from formation.scenario import Scenario, ScenarioError, load
from formation.summary import state_digest
from formation.trace import TRACE_ENV

ROOT = Path(__file__).resolve().parent.parent

CONTROLLERS = ("l1", "pid", "lqr", "dob")
SCALING_N = (3, 10, 20, 50)


def _load(name: str = "paper", **overrides) -> Scenario:
    return load(name, overrides)


def team_scenario(n: int, seconds: float) -> Scenario:
    """The paper scenario with a generated grid team of ``n``, no obstacles and the
    distance-limited graph (what a swarm uses; the complete graph grows as n^2)."""
    return _load(
        "paper",
        **{
            "robots": [],
            "team.count": n,
            "team.layout": "grid",
            "team.spacing_m": 3.0,
            "obstacles": [],
            "graph.kind": "distance",
            "scenario.duration_s": seconds,
            # 51 processes on 2 cores start slowly; a tick may stall while they settle.
            "runtime.startup_timeout_s": 900.0,
            "runtime.deadline_s": 10.0,
            "runtime.watchdog_s": 300.0,
        },
    )


# -- the limit ---------------------------------------------------------------------------------
def round_trips(seconds: float) -> float:
    """Zenoh round trips per second between this process and a child."""
    with contextlib.ExitStack() as stack:
        return measure(_pair(stack, False), "callback+cond", seconds)


def step_costs(sc: Scenario) -> tuple[float, float]:
    """Median us of one plant step and of the slowest agent's tick, the runners' own code."""
    team = Team(sc, 0)
    plant, loops = team.plant, team.loops
    clock = time.perf_counter_ns
    plant_ns: list[int] = []
    agent_ns: dict[int, list[int]] = {i: [] for i in loops}
    for k in range(sc.ticks):
        for ev in team.membership.due(k):
            team.process_event(ev)
        for reading in plant.readings(team.membership.roster):
            i = reading.agent_id
            loop = loops[i]
            loop.offer_reading(reading)
            t0 = clock()
            cmd, share = loop.tick(reading)
            agent_ns[i].append(clock() - t0)
            plant.offer_command(cmd)
            if share is not None:
                for j, other in loops.items():
                    if j != i:
                        other.offer_share(share)
        t0 = clock()
        plant.step()
        plant_ns.append(clock() - t0)
    slowest = max(statistics.median(v) for v in agent_ns.values())
    return statistics.median(plant_ns) / 1e3, slowest / 1e3


def traced_processes(sc: Scenario, seed: int = 0):
    """A processes run with the tick trace on: (result, tick-loop ticks per second)."""
    with tempfile.TemporaryDirectory(prefix="formation-bench-") as folder:
        os.environ[TRACE_ENV] = folder
        try:
            result = run_processes(sc, LaunchOptions(scenario_args(sc), seed))
        finally:
            os.environ.pop(TRACE_ENV, None)
        with np.load(Path(folder) / "plant.npz") as z:
            start = z["t"][:, list(z["marks"]).index("start")]
    ticks = np.flatnonzero(start)
    skip = min(20, len(ticks) // 10)  # the first ticks wait for the links to warm up
    first, last = ticks[skip], ticks[-1]
    rate = (last - first) / ((start[last] - start[first]) / 1e9)
    return result, float(rate)


# -- start-up, recording, memory ------------------------------------------------------------
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "formation.cli", *args]


def startup(seconds: float) -> float:
    """The whole ``formation run paper --mode inprocess --no-record`` minus its simulation."""
    with tempfile.TemporaryDirectory(prefix="formation-bench-") as out:
        argv = _cli("run", "paper", "--mode", "inprocess", "--no-record", "--quiet",
                    "--duration", f"{seconds:g}", "--out", out)  # fmt: skip
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, cwd=ROOT, capture_output=True, env=_child_env())
        total = time.perf_counter() - t0
        sim = json.loads((Path(out) / "summary.json").read_text())["wall_time_s"]
    return total - sim


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def recorded_ratio(sc: Scenario, repeats: int = 2) -> float:
    """Median wall of a recorded in-process run over the median of unrecorded ones."""
    from dashboards.commands import record_run_inprocess

    plain, recorded = [], []
    with tempfile.TemporaryDirectory(prefix="formation-bench-") as folder:
        for r in range(repeats):  # interleaved: the machine's load drifts
            t0 = time.perf_counter()  # both timed whole: set-up, ticks, closing the recording
            run_inprocess(sc, 0)
            plain.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            record_run_inprocess(sc, 0, Path(folder) / f"run{r}.rrd")
            recorded.append(time.perf_counter() - t0)
    return statistics.median(recorded) / statistics.median(plain)


def _role(cmdline: str) -> str | None:
    words = cmdline.split()
    if "formation.cli" not in words:
        return None
    cmd = words[words.index("formation.cli") + 1]
    return {"run": "launcher", "plant": "plant", "agent": "agent", "record": "recorder"}.get(cmd)


def _tree(root: int) -> list[int]:
    """``root`` and every process below it."""
    parents: dict[int, int] = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    parents[int(p)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += [c for c, pp in parents.items() if pp == pid]
    return out


def _hwm_mb(pid: int) -> tuple[str | None, float]:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            role = _role(f.read().replace(b"\0", b" ").decode())
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return role, int(line.split()[1]) / 1024
    except OSError:
        pass
    return None, 0.0


def peak_rss(seconds: float) -> dict[str, float]:
    """Peak RSS (MB) per role of ``formation run paper`` as processes, recorded."""
    peaks = {"agent": 0.0, "plant": 0.0, "launcher": 0.0, "recorder": 0.0}
    with tempfile.TemporaryDirectory(prefix="formation-bench-") as out:
        argv = _cli("run", "paper", "--quiet", "--duration", f"{seconds:g}", "--out", out)
        proc = subprocess.Popen(argv, cwd=ROOT, env=_child_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)  # fmt: skip
        while proc.poll() is None:
            for pid in _tree(proc.pid):
                role, mb = _hwm_mb(pid)
                if role is not None:
                    peaks[role] = max(peaks[role], mb)
            time.sleep(0.1)  # sampling a high-water mark: the last sample before exit is it
        if proc.returncode != 0:
            raise RuntimeError(f"formation run paper exited {proc.returncode}")
    return peaks


# -- scaling -------------------------------------------------------------------------------
def scaling(ns: tuple[int, ...], inproc_s: float, procs_s: float, procs_max: int) -> list[dict]:
    """Ticks per second and real-time factor against team size, in process and as processes."""
    rows = []
    for n in ns:
        sc = team_scenario(n, inproc_s)
        r = run_inprocess(sc, 0)
        tps = r.ticks / r.wall_time
        rows.append({"n": n, "mode": "inprocess", "ticks_per_s": tps,
                     "rtf": tps * sc.control_period})  # fmt: skip
        print(f"  scaling n={n:>3} in process : {tps:8.1f} ticks/s", flush=True)
        if n <= procs_max:
            sc = team_scenario(n, procs_s)
            _, tps = traced_processes(sc)
            rows.append({"n": n, "mode": "processes", "ticks_per_s": tps,
                         "rtf": tps * sc.control_period})  # fmt: skip
            print(f"  scaling n={n:>3} processes  : {tps:8.1f} ticks/s", flush=True)
    return rows


def plot(rows: list[dict], path: Path, note: str) -> None:
    """Cost per tick (ms) against N, in process and as processes, log-log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for mode, style in (("inprocess", "o-"), ("processes", "s--")):
        pts = [(r["n"], 1e3 / r["ticks_per_s"]) for r in rows if r["mode"] == mode]
        if pts:
            ax.plot(*zip(*pts, strict=True), style, label=mode)
    ax.axhline(5.0, color="grey", lw=0.8, ls=":", label="real time (Ts = 5 ms)")
    ax.set(xscale="log", yscale="log", xlabel="robots N", ylabel="wall time per tick (ms)",
           title=f"Cost per tick against team size ({note})")  # fmt: skip
    ax.set_xticks(sorted({r["n"] for r in rows}))
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _controllers(sc: Scenario) -> list[str]:
    out = []
    for c in CONTROLLERS:
        try:
            sc.with_controller(c)
        except ScenarioError:  # a controller this checkout does not have
            continue
        out.append(c)
    return out


# -- the run -------------------------------------------------------------------------------
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None,
                    help="simulated s of the paper runs (default: the scenario's 90 s)")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--plot", type=Path, default=None,
                    help="write the cost-per-tick plot here (PNG; docs/speed-scaling.png is "
                         "one; default: none, so that a run changes no tracked file)")  # fmt: skip
    ap.add_argument("--repeat", type=int, default=2,
                    help="processes runs of the paper scenario (the median is reported)")  # fmt: skip
    ap.add_argument("--scaling-n", default=",".join(map(str, SCALING_N)),
                    help="team sizes for the scaling rows")  # fmt: skip
    ap.add_argument("--scaling-s", type=float, default=4.0,
                    help="simulated s per scaling run in process")  # fmt: skip
    ap.add_argument("--scaling-processes-s", type=float, default=2.0,
                    help="simulated s per scaling run as processes")  # fmt: skip
    ap.add_argument("--scaling-processes-max", type=int, default=50,
                    help="largest team run as processes")  # fmt: skip
    ap.add_argument("--replot", type=Path, default=None, metavar="JSON",
                    help="only draw --plot again from a --json file's scaling rows")  # fmt: skip
    args = ap.parse_args()
    if args.replot:
        if args.plot is None:
            ap.error("--replot draws --plot PNG: give it")
        plot(json.loads(args.replot.read_text())["scaling"], args.plot, f"{os.cpu_count()} cores")
        return 0
    sc = _load("paper")
    if args.duration:
        sc = _load("paper", **{"scenario.duration_s": args.duration})
    loads = [os.getloadavg()[0]]

    # The limit's parts and the processes runs interleaved: the machine's load drifts.
    rtts, plants, agents, rates = [], [], [], []
    for _ in range(max(1, args.repeat)):
        rtts.append(round_trips(2.0))
        p_us, a_us = step_costs(sc)
        plants.append(p_us)
        agents.append(a_us)
        procs, tps = traced_processes(sc)
        rates.append(tps)
    rtt, plant_us, agent_us = (statistics.median(v) for v in (rtts, plants, agents))
    tps_proc = statistics.median(rates)
    limit = 1e6 / (1e6 / rtt + plant_us + agent_us)
    inproc = run_inprocess(sc, 0)
    same = state_digest(procs.final_states) == state_digest(inproc.final_states)
    loads.append(os.getloadavg()[0])
    rtf = {sc.controller: inproc.sim_time / inproc.wall_time}
    for c in _controllers(sc):
        if c not in rtf:
            r = run_inprocess(sc.with_controller(c), 0)
            rtf[c] = r.sim_time / r.wall_time
    start_s = startup(min(sc.duration, 5.0))
    rec_ratio = recorded_ratio(_load("paper", **{"scenario.duration_s": min(sc.duration, 20.0)}))
    # The 20 s run is mostly the recorder child's fixed start-up (Rerun's import): the
    # scenario's whole run, what `formation run paper` records, is printed beside it.
    rec_whole = recorded_ratio(sc) if sc.duration > 20.0 else rec_ratio
    rss = peak_rss(min(sc.duration, 5.0))
    loads.append(os.getloadavg()[0])
    ns = tuple(int(x) for x in args.scaling_n.split(",") if x)
    rows = scaling(ns, args.scaling_s, args.scaling_processes_s, args.scaling_processes_max)
    loads.append(os.getloadavg()[0])
    if args.plot is not None:
        plot(rows, args.plot, f"{os.cpu_count()} cores, load {min(loads):.0f}-{max(loads):.0f}")

    print(f"paper scenario: {sc.ticks} ticks of {sc.control_period * 1e3:g} ms, "
          f"{sc.n_agents} agents; 1-min load average {', '.join(f'{x:.1f}' for x in loads)} "
          f"on {os.cpu_count()} cores; code: {compiled.status()}")  # fmt: skip
    print(f"  zenoh round trip (2 processes)   : {rtt:8.0f} /s ({1e6 / rtt:.0f} us)")
    print(f"  plant step (median)              : {plant_us:8.1f} us")
    print(f"  slowest agent step (median)      : {agent_us:8.1f} us")
    print(f"  lock-step limit                  : {limit:8.0f} ticks/s")
    print(f"  processes, lock-step             : {tps_proc:8.0f} ticks/s "
          f"({tps_proc * sc.control_period:.1f}x real time), {tps_proc / limit:.2f} of the "
          f"limit (runs: {', '.join(f'{r:.0f}' for r in rates)}; the last by the launcher's "
          f"wall, teardown included: {procs.ticks / procs.wall_time:.0f})")  # fmt: skip
    print(f"  same final state digest          : {same}")
    for c, v in rtf.items():
        print(f"  in process, {c:>4}                : {v:8.1f}x real time")
    print(f"  start-up and close (inprocess)   : {start_s:8.2f} s")
    print(f"  recorded / unrecorded (inprocess): {rec_ratio:8.2f} ({min(sc.duration, 20.0):g} s; "
          f"the whole {sc.duration:g} s run: {rec_whole:.2f})")  # fmt: skip
    print("  peak RSS (MB)                    : "
          + ", ".join(f"{k} {v:.0f}" for k, v in rss.items()))  # fmt: skip
    print(f"  {'N':>4} {'mode':>10} {'ticks/s':>9} {'ms/tick':>8} {'rtf':>6}")
    for r in rows:
        print(f"  {r['n']:>4} {r['mode']:>10} {r['ticks_per_s']:>9.1f} "
              f"{1e3 / r['ticks_per_s']:>8.2f} {r['rtf']:>6.2f}")  # fmt: skip
    if args.plot is not None:
        print(f"  plot: {args.plot}")
    if args.json:
        out = {
            "rtt_per_s": rtt,
            "plant_step_us": plant_us,
            "agent_step_us": agent_us,
            "limit_ticks_per_s": limit,
            "processes_ticks_per_s": tps_proc,
            "ratio_to_limit": tps_proc / limit,
            "digest_equal": same,
            "inprocess_rtf": rtf,
            "startup_s": start_s,
            "recorded_ratio": rec_ratio,
            "recorded_ratio_whole_run": rec_whole,  # beyond the contract: the scenario's run
            "rss_mb": rss,
            "scaling": rows,
            "code": compiled.status(),  # beyond the contract: which code was measured
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"  json: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
