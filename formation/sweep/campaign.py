"""A whole sweep: plan, validate, skip what is done, run the rest, tables, report.

    from formation.sweep import load_experiment, run_sweep
    result = run_sweep(load_experiment("experiments/loss-delay.toml"), "runs/sweeps/ld")

The same call runs on the embedded cluster (``scheduler=None``) or on a real one
(``scheduler="tcp://host:8786"``); see :mod:`formation.sweep.engine`.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.run_outputs import missing_folders
from formation.sweep.aggregate import METHOD
from formation.sweep.experiment import Experiment, ExperimentError
from formation.sweep.plan import RunSpec, plan, validate
from formation.sweep.store import Store


@dataclass
class SweepResult:
    """What a sweep did, for its one-line summary."""

    folder: Path
    planned: int
    skipped: int  # already done in an earlier session
    ran: int = 0
    failed: int = 0  # of those that ran now
    interrupted: bool = False
    elapsed_s: float = 0.0
    workers: int = 0
    report: Path | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def line(self, name: str) -> str:
        rate = self.ran / self.elapsed_s if self.elapsed_s > 0 else 0.0
        head = "interrupted" if self.interrupted else "done"
        where = self.report if self.report else self.folder
        return (
            f"{name}: {head}: {self.skipped + self.ran} of {self.planned} runs "
            f"({self.ran} now, {self.skipped} already done), {self.failed} failed, "
            f"{rate:.2f} runs/s on {self.workers} workers in {self.elapsed_s:.0f} s -> {where}"
        )


def table_meta(ex: Experiment, specs: list[RunSpec], code: str) -> dict[str, Any]:
    """The experiment as the table's metadata: enough to rebuild the report from it."""
    return {
        "name": ex.name,
        "description": ex.description,
        "experiment_file": str(ex.path),
        "flags": list(ex.flags),
        "scenario": str(ex.scenario),
        "mode": ex.mode,
        "seeds": ex.seeds,
        "seed": ex.seed,
        "common_seeds": ex.common_seeds,
        "sample": ex.sample,
        "points": ex.points,
        "set": ex.fixed,
        "axes": [a.spec() for a in ex.axes],
        "axes_names": [a.name for a in ex.axes],
        "metrics": list(ex.metrics),
        "plots": list(ex.plots),
        "baseline": ex.baseline,
        "interval": METHOD,
        "planned_runs": len(specs),
        "code": code,
    }


def run_sweep(
    ex: Experiment,
    out: str | Path,
    scheduler: str | None = None,
    workers: int | None = None,
    on_start: Callable[[int, int, int], None] | None = None,
    on_row: Callable[[dict[str, Any], RunSpec], None] | None = None,
    report: bool = True,
    runner: str = "formation.api:run",
    retry_failed: bool = False,
) -> SweepResult:
    """Run ``ex`` into folder ``out``; a second call on the same folder resumes it.

    ``on_start(planned, skipped, workers)`` is called once the cluster is up, ``on_row``
    after each finished run's row is on disk. Ctrl-C (KeyboardInterrupt) stops the sweep
    cleanly: the finished rows stay, the tables are rebuilt, the cluster is closed, and
    the result says ``interrupted``; no report is drawn then (``--report`` does it).
    A failed run counts as done (it would fail again) unless ``retry_failed``.
    """
    from formation.sweep.engine import RunTask, cluster_size, code_fingerprint, connect, run_tasks

    t0 = time.perf_counter()
    unused = _bus_environment(ex)
    specs = validate(ex, plan(ex))
    code = code_fingerprint()
    meta = table_meta(ex, specs, code)
    store = Store(out)
    missing = missing_folders(Path(out))
    made = missing[-1] if missing else None  # the outermost folder made for the sweep
    session = store.open(ex, meta)
    ids = {s.run_id for s in specs}
    done = store.done_ids(failed_too=not retry_failed) & ids
    before = store.compact(ids, meta)  # a table of what is there, even before anything runs
    todo = [s for s in specs if s.run_id not in done]
    result = SweepResult(store.folder, len(specs), len(done))
    if unused:
        result.warnings.append(f"{', '.join(unused)}: not used, in-process runs have no bus")
    result.warnings += _unused_tables(ex)
    other = before[before["code"].notna() & (before["code"] != code[:12])]
    if len(other):
        result.warnings.append(
            f"{len(other)} of the runs already done in {store.folder} were made by other code "
            f"(sources {', '.join(sorted(set(other['code'])))}, now {code[:12]}); "
            "the report marks the table as mixed"
        )
    by_id = {s.run_id: s for s in specs}
    kept: set[str] = set()
    tasks = [
        RunTask(s, str(ex.scenario), ex.scenario_text, ex.mode, ex.metrics, session, runner)
        for s in todo
    ]

    def keep(row: dict[str, Any]) -> None:
        if row["run_id"] in kept:  # handed again after a Ctrl-C in the middle of this
            return
        store.write_row(row)
        kept.add(row["run_id"])
        result.ran += 1
        result.failed += row["status"] != "ok"
        result.rows.append(row)
        if on_row is not None:
            on_row(row, by_id[row["run_id"]])

    try:
        if tasks:
            with connect(scheduler, workers, processes_mode=ex.mode == "processes") as client:
                result.workers = cluster_size(client)
                if on_start is not None:
                    on_start(len(specs), len(done), result.workers)
                result.interrupted = not run_tasks(client, tasks, keep)
        elif on_start is not None:
            on_start(len(specs), len(done), 0)
    except KeyboardInterrupt:  # during cluster start or shutdown
        result.interrupted = True
    except Exception:
        if made is not None and not result.ran:  # no cluster, say: nothing to keep
            shutil.rmtree(made, ignore_errors=True)
        raise
    result.elapsed_s = time.perf_counter() - t0
    store.compact(ids, meta)
    if report and not result.interrupted:
        from formation.sweep.report import build_report

        result.report = build_report(store.folder)
    return result


def _unused_tables(ex: Experiment) -> list[str]:
    """What the scenario file itself sets that in-process runs do not use, said as formation
    run --mode inprocess says it: its [bus] table, its [runtime] keys (clock = "lockstep" is
    what they do). The experiment's own keys for them are refused (formation.sweep.experiment)."""
    import tomllib

    from formation.placement import IN_PROCESS_UNUSED, unused_in_process

    if ex.mode != "inprocess":
        return []
    bus_table, runtime = unused_in_process(tomllib.loads(ex.scenario_text))
    out = []
    if bus_table:
        out.append(f"{ex.scenario}: [bus] table: not used, {IN_PROCESS_UNUSED['bus']}")
    if runtime:
        out.append(f"{ex.scenario}: [runtime] {', '.join(runtime)}: not used, "
                   f"{IN_PROCESS_UNUSED['runtime']}")  # fmt: skip
    return out


def _bus_environment(ex: Experiment) -> list[str]:
    """The ``FORMATION_ZENOH_*`` variables set here that the sweep's runs do not use (in
    process: all); as processes, what its runs cannot share refused (an :class:`ExperimentError`
    before anything starts; a worker of another machine checks its own, formation.sweep.engine)."""
    from bus.session import BusConfigError
    from formation.placement import bus_variables, refuse_for_sweeps

    if ex.mode == "inprocess":
        return bus_variables()
    try:
        refuse_for_sweeps()
    except BusConfigError as exc:
        raise ExperimentError(f'mode = "processes": {exc}') from None
    return []
