"""Where a lock-step tick's time goes in a processes run, from per-tick timestamps.

Every process of a run started with ``FORMATION_TRACE=FOLDER`` writes its
timestamps there (:class:`formation.trace.TickTrace`, one clock for every
process of the machine). This merges them and follows each tick along its
critical path, the agent whose command reached the plant last:

* ``plant readings``: the plant builds the readings of tick k;
* ``sensor publish``: the puts before that agent's reading;
* ``sensor -> agent``: its reading's put until the agent's callback has it;
* ``agent waits``: the agent waits for its neighbours' shares (protocol ticks);
* ``agent compute``: ``AgentLoop.tick`` (the brain's step and its inboxes);
* ``command -> plant``: encode and put the command until the plant's callback has it;
* ``plant wake-up``: that arrival until the plant's tick loop runs again;
* ``plant step``: ``PlantLoop.step``;
* ``plant rest``: progress messages and membership, until tick k + 1 starts.

Run ``python benchmarks/trace_ticks.py FOLDER`` on a traced run's folder, or
``python benchmarks/trace_ticks.py --run [--duration S] [--set KEY=VALUE]``
to trace a processes run of the paper scenario first.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

SEGMENTS = (
    "plant readings",
    "sensor publish",
    "sensor -> agent",
    "agent waits",
    "agent compute",
    "command -> plant",
    "plant wake-up",
    "plant step",
    "plant rest",
)


def load_trace(folder: Path) -> tuple[dict, dict[int, dict]]:
    """The plant's trace and each agent's (first incarnation only: it runs every tick)."""
    with np.load(folder / "plant.npz") as z:
        plant = {k: z[k] for k in z.files}
    agents = {}
    for f in sorted(folder.glob("agent-*.0.npz")):
        with np.load(f) as z:
            agents[int(f.name.split("-")[1].split(".")[0])] = {k: z[k] for k in z.files}
    return plant, agents


def _col(trace: dict, name: str) -> np.ndarray:
    return trace["t"][:, list(trace["marks"]).index(name)]


def breakdown(plant: dict, agents: dict[int, dict], skip: int = 50) -> dict[str, np.ndarray]:
    """Each segment's duration (us) for every complete tick, along the critical path."""
    start, built, woke, stepped = (_col(plant, m) for m in ("start", "built", "woke", "stepped"))
    put, rx = plant["sensor_put"], plant["command_rx"]
    ids = sorted(agents)
    a_rx = np.stack([_col(agents[i], "received") for i in ids], axis=1)
    a_ready = np.stack([_col(agents[i], "ready") for i in ids], axis=1)
    a_done = np.stack([_col(agents[i], "computed") for i in ids], axis=1)
    cmd_rx = rx[:, ids]
    k = np.arange(skip, len(start) - 2)  # the first ticks warm up; the last has no successor
    complete = (cmd_rx[k] > 0).all(axis=1) & (a_done[k] > 0).all(axis=1)
    k = k[complete & (start[k + 1] > 0) & (stepped[k] > 0)]
    c = np.argmax(cmd_rx[k], axis=1)  # the agent whose command came last

    def pick(a: np.ndarray) -> np.ndarray:
        return a[k, c]

    d = {
        "plant readings": built[k] - start[k],
        "sensor publish": put[:, ids][k, c] - built[k],
        "sensor -> agent": pick(a_rx) - put[:, ids][k, c],
        "agent waits": pick(a_ready) - pick(a_rx),
        "agent compute": pick(a_done) - pick(a_ready),
        "command -> plant": pick(cmd_rx) - pick(a_done),
        "plant wake-up": woke[k] - pick(cmd_rx),
        "plant step": stepped[k] - woke[k],
        "plant rest": start[k + 1] - stepped[k],
    }
    out = {name: v / 1e3 for name, v in d.items()}
    out["tick"] = (start[k + 1] - start[k]) / 1e3
    return out


def cpu_per_tick(plant: dict, agents: dict[int, dict]) -> dict[str, float]:
    """CPU time (us) each process spent per tick, over its whole tick loop."""
    ticks = int((_col(plant, "stepped") > 0).sum())
    out = {"plant": float(np.diff(plant["cpu_ns"])[0]) / 1e3 / ticks}
    for i, a in agents.items():
        out[f"agent {i}"] = float(np.diff(a["cpu_ns"])[0]) / 1e3 / ticks
    return out


def table(d: dict[str, np.ndarray]) -> str:
    """The breakdown as text: median, mean and share of the mean tick per segment."""
    total = d["tick"].mean()
    lines = [f"{'segment':<18} {'median us':>10} {'mean us':>9} {'of tick':>8}"]
    for name in SEGMENTS:
        v = d[name]
        lines.append(f"{name:<18} {np.median(v):>10.1f} {v.mean():>9.1f} {v.mean() / total:>8.1%}")
    t = d["tick"]
    lines.append(f"{'tick':<18} {np.median(t):>10.1f} {total:>9.1f} {'':>8}  "
                 f"({1e6 / total:.0f} ticks/s, {len(t)} ticks)")  # fmt: skip
    return "\n".join(lines)


def traced_run(folder: Path, duration: float, overrides: dict) -> None:
    """A processes run of the paper scenario with every process tracing into ``folder``."""
    os.environ["FORMATION_TRACE"] = str(folder)
    from formation.launcher import LaunchOptions, run_processes, scenario_args
    from formation.scenario import load

    sc = load("paper", {"scenario.duration_s": duration, **overrides})
    r = run_processes(sc, LaunchOptions(scenario_args(sc), 0))
    print(f"{r.ticks} ticks in {r.wall_time:.2f} s: {r.ticks / r.wall_time:.0f} ticks/s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", type=Path, help="a traced run's folder")
    ap.add_argument("--run", action="store_true", help="trace a processes run first")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s of --run")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override for --run (TOML value)")  # fmt: skip
    args = ap.parse_args()
    if args.run:
        import tomllib

        overrides = {}
        for kv in args.set:
            key, _, value = kv.partition("=")
            overrides[key] = tomllib.loads(f"v = {value}")["v"]
        folder = args.folder or Path(tempfile.mkdtemp(prefix="formation-trace-"))
        traced_run(folder, args.duration, overrides)
    elif args.folder is None:
        ap.error("give a traced run's folder, or --run")
    else:
        folder = args.folder
    plant, agents = load_trace(folder)
    print(f"trace {folder}: plant + {len(agents)} agents; load average {os.getloadavg()[0]:.2f}")
    print(table(breakdown(plant, agents)))
    cpu = cpu_per_tick(plant, agents)
    print("CPU per tick (us): " + ", ".join(f"{k} {v:.0f}" for k, v in cpu.items())
          + f"; all {sum(cpu.values()):.0f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
