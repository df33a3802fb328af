"""In-process speed, side by side for one or more checkouts: where a tick's CPU goes, and rates.

For each checkout (``--root``, default: this one), interleaved so that the
machine's load drifts over all of them alike, in a fresh interpreter each:

* ``parts``: the CPU (thread time) of one tick of a scenario (``--parts``, default the
  paper's with LQR) split into its stages (plant readings, offering them, the agents'
  ``RobotAgent.step``, their ``RobotAgent.receive`` of shares, the rest of
  ``AgentLoop.tick``, commands and shares offered (a command as the in-process runner hands it
  over: ``PlantLoop.take_command`` where the checkout has it), ``PlantLoop.step`` around the
  world, ``World.step``), in us per tick;
* ``rates``: the real-time factor of ``run_inprocess`` per case ``NAME:CONTROLLER:S``
  (``NAME`` a scenario, or ``teamN``: scenarios/swarm50.toml with ``team.count = N``),
  by CPU time (what the code costs) and by wall time (what the loaded machine gave),
  with the final state's digest (equal digests: the same run bit for bit).

CPU time is reported because the machine is shared: wall time there is CPU time
divided by the share of a core the run got. Run:
``python benchmarks/bench_inprocess.py [--root DIR ...] [--cases CASES] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SWARM = ROOT / "scenarios" / "swarm50.toml"

RATE = r"""
import json, sys, time
name, ctrl, dur, swarm = sys.argv[2], sys.argv[3], float(sys.argv[4]), sys.argv[5]
from formation.inprocess import run_inprocess
from formation.scenario import load
from formation.summary import state_digest
over = {"scenario.duration_s": dur}
if ctrl != "-":
    over["controller.motion"] = ctrl
if name.startswith("team"):
    name, over["team.count"] = swarm, int(name[4:])
sc = load(name, over)
if sc.n_agents > 7:
    import scipy.optimize  # noqa: F401  the large team's assignment: an import, not the loop
c0 = time.process_time()
r = run_inprocess(sc, 0)
cpu = time.process_time() - c0
print(json.dumps({"cpu_rtf": r.sim_time / cpu, "wall_rtf": r.sim_time / r.wall_time,
                  "digest": state_digest(r.final_states)[:16]}))
"""

PARTS = r"""
import json, sys, time
from formation.inprocess import Team
from formation.scenario import load
name, over = sys.argv[4], {"scenario.duration_s": float(sys.argv[2])}
if sys.argv[3] != "-":
    over["controller.motion"] = sys.argv[3]
if name.startswith("team"):
    name, over["team.count"] = sys.argv[5], int(name[4:])
sc = load(name, over)
if sc.n_agents > 7:
    import scipy.optimize  # noqa: F401  the large team's assignment: an import, not the loop
team = Team(sc, 0)
clock = time.thread_time_ns
acc = dict.fromkeys(("readings", "offer reading", "agent step", "agent receive", "agent loop rest",
                     "offer command", "offer shares", "plant loop rest", "world step"), 0)
plant, loops = team.plant, team.loops
take = getattr(plant, "take_command", plant.offer_command)  # the runner's hand-over, where there is one
def timed(fn, key):
    def run(*a, **k):
        t0 = clock(); out = fn(*a, **k); acc[key] += clock() - t0
        return out
    return run
for loop in loops.values():
    loop.agent.step = timed(loop.agent.step, "agent step")
    loop.agent.receive = timed(loop.agent.receive, "agent receive")
plant.world.step = timed(plant.world.step, "world step")
t_start = clock()
for k in range(sc.ticks):
    for ev in team.membership.due(k):
        team.process_event(ev)
    t0 = clock(); readings = plant.readings(team.membership.roster); acc["readings"] += clock() - t0
    for reading in readings:
        loop = loops[reading.agent_id]
        t0 = clock(); loop.offer_reading(reading); t1 = clock()
        cmd, share = loop.tick(reading); t2 = clock()
        take(cmd); t3 = clock()
        if share is not None:
            for j, other in loops.items():
                if j != reading.agent_id:
                    other.offer_share(share)
        acc["offer reading"] += t1 - t0; acc["agent loop rest"] += t2 - t1
        acc["offer command"] += t3 - t2; acc["offer shares"] += clock() - t3
    t0 = clock(); plant.step(); acc["plant loop rest"] += clock() - t0
total = clock() - t_start
acc["agent loop rest"] -= acc["agent step"] + acc["agent receive"]
acc["plant loop rest"] -= acc["world step"]
acc["tick"] = total
print(json.dumps({k: v / sc.ticks / 1e3 for k, v in acc.items()}))
"""


def _run(code: str, root: str, *args: str, sources: bool = False) -> dict:
    """``code`` in a fresh interpreter importing the checkout at ``root`` (its argv[1]);
    ``sources``: with the compiled build off (a compiled class cannot be wrapped)."""
    env = {**os.environ, "PYTHONPATH": str(Path(root).resolve())}
    if sources:
        env["FORMATION_COMPILED"] = "0"
    # In ``root``: ``python -c`` puts the working directory first on sys.path, ahead of
    # PYTHONPATH, so run from elsewhere every root would import the caller's checkout.
    out = subprocess.run([sys.executable, "-c", code, root, *args], capture_output=True,
                         text=True, env=env, cwd=root)  # fmt: skip
    if out.returncode:
        raise SystemExit(f"bench_inprocess: {args}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", action="append", default=None, help="a checkout (repeatable)")
    ap.add_argument("--cases", default="paper:l1:20,paper:pid:20,paper:lqr:20",
                    help="NAME:CONTROLLER:S,... (CONTROLLER '-': the scenario's)")  # fmt: skip
    ap.add_argument("--parts-s", type=float, default=20.0,
                    help="simulated s of the parts run (0: no parts run)")  # fmt: skip
    ap.add_argument("--parts", default="lqr:paper",
                    help="CONTROLLER:NAME of the parts run (NAME a scenario or teamN)")  # fmt: skip
    ap.add_argument("--repeat", type=int, default=2, help="interleaved repetitions (medians)")
    args = ap.parse_args()
    roots = [str(Path(r).resolve()) for r in (args.root or [ROOT])]
    cases = [tuple(c.split(":")) for c in args.cases.split(",") if c]
    parts: dict[str, list[dict]] = {r: [] for r in roots}
    rates: dict[tuple, list[dict]] = {}
    for _ in range(max(1, args.repeat)):
        for r in roots if args.parts_s > 0 else ():
            parts[r].append(_run(PARTS, r, f"{args.parts_s:g}", *args.parts.split(":"),
                                 str(SWARM), sources=True))  # fmt: skip
        for case in cases:
            for r in roots:
                rates.setdefault((case, r), []).append(_run(RATE, r, *case, str(SWARM)))
    print(f"1-min load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (at the end)")
    if args.parts_s > 0:
        ctrl, name = args.parts.split(":")
        print(f"CPU us per tick, {name}, controller {ctrl}, {args.parts_s:g} s (medians; the "
              "sources: the stages are timed by wrapping methods, which a compiled class "
              "refuses):")  # fmt: skip
        print(f"  {'stage':16s}" + "".join(f"{Path(r).name[-14:]:>16s}" for r in roots))
        for k in parts[roots[0]][0]:
            row = (statistics.median(p[k] for p in parts[r]) for r in roots)
            print(f"  {k:16s}" + "".join(f"{v:16.1f}" for v in row))
    print("real-time factor, by CPU time (by wall time) [digest]:")
    for case in cases:
        cells = []
        for r in roots:
            v = rates[(case, r)]
            cpu = statistics.median(x["cpu_rtf"] for x in v)
            wall = statistics.median(x["wall_rtf"] for x in v)
            cells.append(f"{cpu:8.2f} ({wall:6.2f}) [{v[0]['digest'][:8]}]")
        print(f"  {':'.join(case):18s}" + "   ".join(cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
