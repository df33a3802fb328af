"""The campaign's overhead per run: a sweep's time per run against plain runs of the same points.

    python -m formation.sweep.bench [EXPERIMENT] [--runs N] [--duration S]

Runs the first N runs of the experiment (default: L1/PID x loss 0/0.3 on 3 s of the paper
scenario) twice, in this order:

1. plain: ``formation.api.run(formation.scenario.load(scenario, overrides), seed)`` one
   after the other in this process (after one untimed warm-up run, as a worker is warm);
2. swept: the same runs as Dask tasks on an embedded cluster of ONE worker process, so both
   run one at a time on one core; timed from submission to the last row on disk.

Prints both per-run times and their difference, the campaign overhead per run (scheduling,
shipping the task and the row, rebuilding the scenario, writing the row), plus the
cluster's start-up, which a sweep pays once. It also checks the digests agree.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

DEFAULT = """
[experiment]
name = "bench"
scenario = "paper"
[set]
scenario.duration_s = {duration}
[axes]
controller.motion = ["l1", "pid"]
faults.loss = [0.0, 0.3]
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m formation.sweep.bench", description=__doc__.split("\n")[0]
    )  # noqa: E501
    p.add_argument("experiment", nargs="?", type=Path, default=None)
    p.add_argument("--runs", type=int, default=8, help="how many runs of the experiment")
    p.add_argument("--duration", type=float, default=3.0, help="every run's simulated seconds")
    args = p.parse_args(argv)

    from formation.api import run
    from formation.scenario import load
    from formation.sweep.engine import RunTask, connect, run_tasks
    from formation.sweep.experiment import load_experiment
    from formation.sweep.plan import plan, validate
    from formation.sweep.store import Store

    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as tmp:
        path = args.experiment
        if path is None:
            path = Path(tmp) / "bench.toml"
            path.write_text(DEFAULT.format(duration=args.duration))
        ex = load_experiment(path, seeds=max(1, args.runs), duration=args.duration)
        specs = validate(ex, plan(ex))[: args.runs]

        run(load(ex.scenario, specs[0].overrides), specs[0].seed, ex.mode)  # warm-up, untimed
        plain, digests = [], {}
        for s in specs:
            t0 = time.perf_counter()
            summary = run(load(ex.scenario, s.overrides), s.seed, ex.mode)
            plain.append(time.perf_counter() - t0)
            digests[s.run_id] = summary["final_state_digest"]

        store = Store(Path(tmp) / "out")
        store.open(ex, {})
        tasks = [RunTask(s, str(ex.scenario), ex.scenario_text, ex.mode, ex.metrics) for s in specs]
        rows = []
        t0 = time.perf_counter()
        with connect(workers=1) as client:
            started = time.perf_counter()
            run_tasks(client, tasks, lambda row: (store.write_row(row), rows.append(row)))
            swept = time.perf_counter() - started
        startup = started - t0

    same = all(r["final_state_digest"] == digests[r["run_id"]] for r in rows)
    per_plain = statistics.fmean(plain)
    per_swept = swept / len(rows)
    in_task = statistics.fmean(r["run_time_s"] for r in rows)
    loop = statistics.fmean(r["wall_time_s"] for r in rows)
    print(f"{len(rows)} runs of {ex.name} ({args.duration:g} s simulated each), one at a time:")
    print(
        f"  plain formation.api.run      {per_plain:6.3f} s per run (of which the simulation loop {loop:.3f} s)"
    )  # noqa: E501
    print(
        f"  swept, 1 Dask worker         {per_swept:6.3f} s per run (inside the task {in_task:.3f} s)"
    )  # noqa: E501
    print(
        f"  campaign overhead per run    {per_swept - per_plain:+6.3f} s ({(per_swept / per_plain - 1) * 100:+.1f} %)"
    )  # noqa: E501
    print(f"  cluster start-up, once       {startup:6.3f} s")
    print(f"  digests equal to the plain runs: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
