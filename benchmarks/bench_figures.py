"""What a run waits for its figures, and where the whole command's time goes (a benchmark,
not a test).

Prints, measured in this one run:

* the figure stage as ``formation run`` has it: a :class:`dashboards.figure_worker.FigureWorker`
  started ``--head-start`` seconds before its job (the run's simulation), then the wall time
  of ``draw`` (the job pickled, both PNGs written), ``--repeat`` times, and the median;
* drawn in this process instead (``write_figures``, matplotlib already imported), for
  comparison: first and second figure pair;
* with ``--whole``, the whole ``formation run paper --mode inprocess --no-record`` command
  by phase (imports, set-up, simulation, after the simulation), ``--repeat`` times.

The job is the paper's 90 s run (simulated once at the start), or a run folder's
``history.npz`` and ``summary.json`` (``--folder``).

Run: ``.venv/bin/python benchmarks/bench_figures.py [--repeat 5] [--whole] [--folder DIR]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

PHASES = """
import sys, time
t0 = time.perf_counter()
import formation.cli as cli
import formation.inprocess as ip
t1 = time.perf_counter()
marks = {}
run = ip.run_inprocess
def timed(*a, **k):
    marks["start"] = time.perf_counter()
    try:
        return run(*a, **k)
    finally:
        marks["end"] = time.perf_counter()
for mod in list(sys.modules.values()):
    if getattr(mod, "run_inprocess", None) is run:
        mod.run_inprocess = timed
sys.argv = ["formation", "run", "paper", "--mode", "inprocess", "--no-record", "--out", sys.argv[1],
            "--replace"]
try:
    cli.main()
except SystemExit:
    pass
t2 = time.perf_counter()
print(t1 - t0, marks["start"] - t1, marks["end"] - marks["start"], t2 - marks["end"])
"""


def job(folder: str | None) -> tuple[dict, dict]:
    """(history, summary) of a run folder, or of the paper's run simulated now."""
    import numpy as np

    if folder is None:
        from formation import summary as summary_mod
        from formation.inprocess import run_inprocess
        from formation.scenario import load

        sc = load("paper")
        result = run_inprocess(sc, sc.seed)
        return result.history.arrays(), summary_mod.build(sc, result, "inprocess", sc.seed)
    return dict(np.load(Path(folder) / "history.npz")), json.loads(
        (Path(folder) / "summary.json").read_text()
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--head-start", type=float, default=3.0, help="s the worker waits for its job")
    ap.add_argument("--folder", help="a run folder (history.npz, summary.json) to draw")
    ap.add_argument("--whole", action="store_true", help="also time the whole command by phase")
    args = ap.parse_args()

    from dashboards.figure_worker import FigureWorker
    from dashboards.figures import write_figures
    from dashboards.runinfo import RunInfo
    from formation.scenario import load

    h, summary = job(args.folder)
    scenario = load("paper")
    with tempfile.TemporaryDirectory() as tmp:
        waits = []
        for k in range(args.repeat):
            worker = FigureWorker()
            time.sleep(args.head_start)  # the run's simulation, while the worker starts
            t = time.perf_counter()
            worker.draw(h, summary, scenario, Path(tmp) / f"w{k}")
            waits.append(time.perf_counter() - t)
        print("figure stage (FigureWorker.draw after a head start): " + " ".join(f"{w:.3f}" for w in waits)
              + f" s; median {statistics.median(waits):.3f} s")  # fmt: skip
        info = RunInfo.from_scenario(scenario)
        here = []
        for k in range(2):
            t = time.perf_counter()
            write_figures(h, summary, info, Path(tmp) / f"h{k}")
            here.append(time.perf_counter() - t)
        print(f"drawn in this process: first {here[0]:.3f} s, second {here[1]:.3f} s")
        if args.whole:
            rows = []
            for k in range(args.repeat):
                t = time.perf_counter()
                out = subprocess.run([sys.executable, "-c", PHASES, str(Path(tmp) / f"run{k}")],
                                     cwd=ROOT, capture_output=True, text=True, check=True)  # fmt: skip
                total = time.perf_counter() - t
                rows.append([*map(float, out.stdout.split()[-4:]), total])
            names = ("imports", "set-up", "simulation", "after it", "whole command")
            for i, name in enumerate(names):
                vals = [r[i] for r in rows]
                print(f"{name:>14}: median {statistics.median(vals):.3f} s  (" +
                      " ".join(f"{v:.3f}" for v in vals) + ")")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
