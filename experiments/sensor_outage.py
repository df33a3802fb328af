"""A sensor outage on one robot, with and without the brain's sensor timeout (docs/model.md,
"Communication and faults": ``[controller] blind_hold_s``), and print one table.

    .venv/bin/python experiments/sensor_outage.py                       # the paper, robot 0
    .venv/bin/python experiments/sensor_outage.py --controllers l1,pid --holds none,0.1,0.2
    .venv/bin/python experiments/sensor_outage.py --scenario my.toml --robot 2 --at 20

Per controller and ``blind_hold_s``: for each outage length (robot ``--robot``'s sensor link
cut from ``--at`` s), the robots that fell and the formation error at the end of the run.
In process, seed 0.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from formation import summary as summary_mod  # noqa: E402
from formation.inprocess import run_inprocess  # noqa: E402
from formation.scenario import load  # noqa: E402


def outage_row(scenario: str, controller: str, hold: str, robot: int, at: float,
               outages: list[float], duration: float) -> str:  # fmt: skip
    """One table row: ``falls / final error`` per outage length."""
    cells = []
    for length in outages:
        sc = load(scenario, {
            "scenario.duration_s": duration,
            "controller.motion": controller,
            "controller.blind_hold_s": hold if hold == "none" else float(hold),
            "faults.partitions": [{"links": [["plant", robot]], "start_s": at,
                                   "end_s": at + length}],
        })  # fmt: skip
        s = summary_mod.build(sc, run_inprocess(sc, 0), "inprocess", 0)
        cells.append(f"{s['fallen']} fell, {s['formation_error_m']['final']:.3f} m")
    return f"| {controller} | {hold} | " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="paper", help="a shipped name or a file")
    ap.add_argument("--controllers", default="l1,lqr,pid,dob")
    ap.add_argument("--holds", default="none,0.2", help='blind_hold_s values ("none": never)')
    ap.add_argument("--outages", default="0.3,0.4,1,3", help="outage lengths, s")
    ap.add_argument("--robot", type=int, default=0)
    ap.add_argument("--at", type=float, default=10.0, help="the outage starts here, s")
    ap.add_argument("--duration", type=float, default=30.0, help="run length, s")
    args = ap.parse_args(argv)
    outages = [float(v) for v in args.outages.split(",")]
    print("| controller | blind_hold_s | " + " | ".join(f"{v:g} s outage" for v in outages) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in outages) + " |")
    for controller in args.controllers.split(","):
        for hold in args.holds.split(","):
            print(outage_row(args.scenario, controller, hold, args.robot, args.at, outages,
                             args.duration), flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
