"""The sources against their mypyc build (``python3 dev.py compile``), side by side in one run.

Each case runs in process in a child Python with ``FORMATION_COMPILED=0`` (the sources) and
``=1`` (the build), interleaved, ``--repeat`` times; it prints the real-time factor by CPU
time (``time.process_time``: the other core's load does not move it) and the final state's
digest, which must be the same for both (a benchmark, not a test: it prints, it does not
assert). Without a fresh build it says so and stops.

Run: ``.venv/bin/python benchmarks/bench_compiled.py [--repeat N] [--duration S]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from formation import compiled

CASES = {
    "L1": {},
    "PID": {"controller.motion": "pid"},
    "LQR": {"controller.motion": "lqr"},
    "DOB": {"controller.motion": "dob"},
    "L1, 20 % loss, 20 ms delay": {"faults.loss": 0.2, "faults.delay_ms": 20.0},
}
CHILD = """
import json, sys, time
from formation import compiled
from formation.inprocess import run_inprocess
from formation.scenario import load
from formation.summary import state_digest
sc = load("paper", json.loads(sys.argv[1]))
t = time.process_time()
r = run_inprocess(sc, 0)
cpu = time.process_time() - t
print(json.dumps({"rtf": sc.duration / cpu, "digest": state_digest(r.final_states)[:16],
                  "code": compiled.status()}))
"""


def one(overrides: dict, switch: str) -> dict:
    env = dict(os.environ, **{compiled.ENV: switch})
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(overrides)], env=env,
                         capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s per run")
    args = ap.parse_args()
    manifest = compiled.read_manifest()
    if manifest is None or compiled.stale_sources(manifest):
        print("no fresh compiled build: run `python3 dev.py compile` first")
        return 0
    print(f"paper scenario, {args.duration:g} s, in process, CPU time; load "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")  # fmt: skip
    print(f"  {'case':<28} {'sources':>9} {'compiled':>9} {'ratio':>6}  digests")
    for name, extra in CASES.items():
        overrides = {"scenario.duration_s": args.duration, **extra}
        runs: dict[str, list[dict]] = {"0": [], "1": []}
        for _ in range(max(1, args.repeat)):
            for switch in ("0", "1"):  # interleaved: the machine's load drifts
                runs[switch].append(one(overrides, switch))
        if not runs["1"][0]["code"].startswith("compiled"):
            print(f"  the build was not used: {runs['1'][0]['code']}")
            return 1
        src, comp = (statistics.median(r["rtf"] for r in runs[k]) for k in ("0", "1"))
        digests = {r["digest"] for k in runs for r in runs[k]}
        same = "equal " + digests.pop() if len(digests) == 1 else f"DIFFER {sorted(digests)}"
        print(f"  {name:<28} {src:>8.1f}x {comp:>8.1f}x {comp / src:>6.2f}  {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
