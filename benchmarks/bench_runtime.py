"""Lock-step speed of the paper's scenario: processes vs in-process vs the Zenoh round trip.

Prints, measured in this one run on this machine:

* the Zenoh round trip between two processes (callback + condition receive,
  the agents' way), as round trips per second;
* lock-step ticks per second of the paper's scenario as processes (plant +
  3 agents over Zenoh) and in one process, with their real-time factors;
* the ratios: processes / in-process, and processes / round-trip rate (the
  physical limit of lock-step is about one round trip per tick);
* the in-process real-time factor for each motion controller.

Run: ``.venv/bin/python benchmarks/bench_runtime.py [--duration S]``. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_bus import _pair, measure  # noqa: E402

from formation.inprocess import run_inprocess  # noqa: E402
from formation.launcher import LaunchOptions, run_processes  # noqa: E402
from formation.scenario import SCENARIO_DIR, load  # noqa: E402
from formation.summary import state_digest  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--duration", type=float, default=None, help="simulated seconds (default: the scenario's)"
    )
    args = ap.parse_args()
    path = str(SCENARIO_DIR / "paper.toml")
    sc = load(path)
    if args.duration:
        sc = dataclasses.replace(sc, duration=args.duration)

    with contextlib.ExitStack() as stack:
        s = _pair(stack, False)
        rtt = measure(s, "callback+cond", 2.0)

    inproc = run_inprocess(sc, 0)

    if args.duration:
        # Children read the file: write the shortened scenario next to a temp copy.
        import tempfile

        text = Path(path).read_text().replace("duration_s = 90.0", f"duration_s = {args.duration}")
        tmp = Path(tempfile.mkdtemp()) / "paper.toml"
        tmp.write_text(text)
        path = str(tmp)
    procs = run_processes(sc, LaunchOptions([path], 0))

    same = state_digest(procs.final_states) == state_digest(inproc.final_states)
    tps_proc = procs.ticks / procs.wall_time
    tps_in = inproc.ticks / inproc.wall_time
    print(f"paper scenario: {sc.ticks} ticks of {sc.control_period * 1e3:g} ms, 3 agents; "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    print(f"  zenoh round trip (2 processes, callback+cond): {rtt:8.0f} round trips/s "
          f"({1e6 / rtt:.0f} us)")  # fmt: skip
    print(f"  lock-step, processes : {tps_proc:8.0f} ticks/s  "
          f"{procs.sim_time / procs.wall_time:6.1f}x real time "
          f"(start-up {procs.extra['processes']['startup_s']:.1f} s not counted)")  # fmt: skip
    print(f"  lock-step, in-process: {tps_in:8.0f} ticks/s  "
          f"{inproc.sim_time / inproc.wall_time:6.1f}x real time")  # fmt: skip
    print(f"  ratio processes / in-process      : {tps_proc / tps_in:.3f}")
    print(f"  ratio processes / round-trip rate : {tps_proc / rtt:.3f}")
    print(f"  same final state digest: {same}")
    for controller in ("lqr", "pid", "l1"):
        r = run_inprocess(sc.with_controller(controller), 0)
        print(f"  in-process {controller:>3}: {r.sim_time / r.wall_time:6.1f}x real time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
