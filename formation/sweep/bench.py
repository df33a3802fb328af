"""The campaign's overhead per run: a sweep's time per run against plain runs of the same points.

    python -m formation.sweep.bench [EXPERIMENT] [--runs N] [--duration S]

On the first N runs of the experiment (default: L1/PID x loss 0/0.3 on 3 s of the paper
scenario), after one untimed warm-up run (a worker is warm too):

1. in this process, alternating run by run so a shared machine's load hits both alike:
   plain ``formation.api.run(formation.scenario.load(scenario, overrides), seed)``, and
   the sweep's task body :func:`formation.sweep.engine.execute` (scenario from the shipped
   text, run, row): their difference is the overhead inside the task;
2. the same tasks on an embedded Dask cluster of ONE worker process, timed from submission
   to the last row on disk: the time per run beyond the task's own is the overhead of
   scheduling, shipping the task and the row, and writing the row file.

Prints the per-run times, both overheads and their sum, the cluster's start-up (paid once
per sweep), and whether the digests agree with the plain runs.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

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
    from formation.sweep.engine import RunTask, connect, execute, run_tasks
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

        tasks = [RunTask(s, str(ex.scenario), ex.scenario_text, ex.mode, ex.metrics) for s in specs]
        run(load(ex.scenario, specs[0].overrides), specs[0].seed, ex.mode)  # warm-up, untimed
        plain, body, digests, body_digests = [], [], {}, {}
        for i, (s, task) in enumerate(zip(specs, tasks)):
            for which in (0, 1) if i % 2 == 0 else (1, 0):
                t0 = time.perf_counter()
                if which == 0:
                    summary = run(load(ex.scenario, s.overrides), s.seed, ex.mode)
                    plain.append(time.perf_counter() - t0)
                    digests[s.run_id] = summary["final_state_digest"]
                else:
                    row = execute(task)
                    body.append(time.perf_counter() - t0)
                    body_digests[s.run_id] = row["final_state_digest"]

        # the parts that differ, timed alone (medians of 30: robust to a loaded machine)
        from formation.sweep.engine import ok_row, scenario_of

        s0 = specs[0]
        t_load = _median(lambda: load(ex.scenario, s0.overrides))
        t_text = _median(lambda: scenario_of(str(ex.scenario), ex.scenario_text, s0.overrides))
        t_row = _median(lambda: ok_row(tasks[0], summary))

        store = Store(Path(tmp) / "out")
        store.open(ex, {})
        rows: list[dict[str, Any]] = []

        def keep(row: dict[str, Any]) -> None:
            store.write_row(row)
            rows.append(row)

        t0 = time.perf_counter()
        with connect(workers=1) as client:
            started = time.perf_counter()
            run_tasks(client, tasks, keep)
            swept = time.perf_counter() - started
        startup = started - t0

    same = body_digests == digests and all(
        r["final_state_digest"] == digests[r["run_id"]] for r in rows
    )
    # medians: on a shared machine one run can take twice another; pairs share the load
    per_plain, per_body = statistics.median(plain), statistics.median(body)
    inside = statistics.median(b - a for a, b in zip(plain, body))
    per_swept = swept / len(rows)
    in_task = statistics.fmean(r["run_time_s"] for r in rows)  # same runs as per_swept: mean
    loop = statistics.fmean(r["wall_time_s"] for r in rows)
    outside = per_swept - in_task
    print(f"{len(rows)} runs of {ex.name} ({args.duration:g} s simulated each), one at a time:")
    print(
        f"  plain formation.api.run           {per_plain:6.3f} s per run (median) (simulation loop {loop:.3f} s)"
    )  # noqa: E501
    print(
        f"  the sweep's task body, here       {per_body:6.3f} s per run (median): overhead inside the task (median of pairs) {inside:+.3f} s"
    )  # noqa: E501
    print(
        f"  swept on 1 Dask worker            {per_swept:6.3f} s per run (task {in_task:.3f} s): overhead outside it {outside:+.3f} s"
    )  # noqa: E501
    print(
        f"  campaign overhead per run         {inside + outside:+6.3f} s ({(inside + outside) / per_plain * 100:+.1f} % of a plain run)"
    )  # noqa: E501
    print(f"  cluster start-up, once per sweep  {startup:6.3f} s")
    print(
        f"  alone: load() {t_load * 1e3:.2f} ms, the task's scenario from cached text {t_text * 1e3:.2f} ms, the row {t_row * 1e3:.2f} ms"
    )  # noqa: E501
    print(f"  digests equal to the plain runs:  {same}")
    return 0 if same else 1


def _median(f, n: int = 30) -> float:
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


if __name__ == "__main__":
    raise SystemExit(main())
