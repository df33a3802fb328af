"""``formation sweep``: run an experiment file, or rebuild a sweep's report.

    formation sweep experiments/loss-delay.toml --out runs/sweeps/loss-delay
    formation sweep experiments/loss-delay.toml --out DIR --scheduler tcp://HOST:8786
    formation sweep --report DIR

``formation/cli.py`` registers it like the dashboards' commands::

    from formation.sweep import cli as sweep_cli
    handlers = {**commands.add_all(sub), **sweep_cli.add_all(sub)}

It also runs alone: ``python -m formation.sweep.cli FILE --out DIR``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.progress import TaskID

DEFAULT_OUT = Path("runs") / "sweeps"


def add_sweep_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sweep",
        help="run a fault-injection campaign (experiment file) on Dask, or rebuild its report",
        description=(
            "Run every point x seed of an experiment file as Dask tasks (an embedded "
            "cluster sized to this machine, or --scheduler), one row per run written as it "
            "finishes; run again on the same --out to resume. Writes results.parquet, "
            "results.csv, aggregate.csv, figures/ and report.md."
        ),
    )
    p.add_argument("experiment", nargs="?", type=Path, default=None, help="experiment file (TOML)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"results folder (default: {DEFAULT_OUT}/<experiment name>)",
    )
    p.add_argument("--seeds", type=int, default=None, help="override the file's seed count")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="override every run's scenario.duration_s (quick looks)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="a Dask scheduler, e.g. tcp://HOST:8786 (default: an embedded cluster)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="embedded cluster: worker processes (default: one per core)",
    )
    p.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="DIR",
        help="only rebuild DIR's aggregate, figures and report.md from its table",
    )
    p.add_argument("--no-report", action="store_true", help="tables only, no figures or report")
    p.add_argument(
        "--retry-failed", action="store_true", help="run the failed runs of DIR again, too"
    )
    return p


def add_all(subparsers) -> dict[str, Any]:
    """Add ``sweep``; returns {command: handler} (as ``dashboards.commands.add_all``)."""
    add_sweep_parser(subparsers)
    return {"sweep": cmd_sweep}


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the sweep (or rebuild a report); errors are one line on stderr, exit code 2."""
    from formation.scenario import ScenarioError
    from formation.sweep.engine import EngineError
    from formation.sweep.experiment import ExperimentError

    try:
        if args.report is not None:
            if args.experiment is not None:
                raise ExperimentError("--report DIR rebuilds a report: give no experiment file")
            _refuse_run_flags(args)
            from formation.sweep.report import build_report

            print(build_report(args.report))
            return 0
        if args.experiment is None:
            raise ExperimentError("an experiment file is needed (or --report DIR)")
        if args.workers is not None and (args.workers < 1 or args.scheduler):
            raise ExperimentError("--workers: a number >= 1, for the embedded cluster only")
        return _sweep(args)
    except (ExperimentError, ScenarioError, EngineError) as exc:
        print(f"formation sweep: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formation sweep: interrupted", file=sys.stderr)
        return 130


# The flags of a sweep's runs: --report DIR makes none, so with it they would do nothing.
RUN_FLAGS = (("--out", "out"), ("--seeds", "seeds"), ("--duration", "duration"),
             ("--scheduler", "scheduler"), ("--workers", "workers"), ("--no-report", "no_report"),
             ("--retry-failed", "retry_failed"))  # fmt: skip


def _refuse_run_flags(args: argparse.Namespace) -> None:
    from formation.sweep.experiment import ExperimentError

    # "is not": --seeds 0 or --workers 0 is given too (0 == False)
    given = [flag for flag, name in RUN_FLAGS
             if getattr(args, name) is not None and getattr(args, name) is not False]  # fmt: skip
    if given:
        raise ExperimentError(f"--report DIR only rebuilds DIR's report from its table: "
                              f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} for "
                              "running a sweep; give no experiment flags with it")  # fmt: skip


def _sweep(args: argparse.Namespace) -> int:
    from formation.sweep.campaign import run_sweep
    from formation.sweep.experiment import load_experiment

    ex = load_experiment(args.experiment, seeds=args.seeds, duration=args.duration)
    out = args.out or DEFAULT_OUT / ex.name
    bar = _Progress(ex.name)
    with bar:
        result = run_sweep(
            ex,
            out,
            scheduler=args.scheduler,
            workers=args.workers,
            on_start=bar.start,
            on_row=bar.row,
            report=not args.no_report,
            retry_failed=args.retry_failed,
        )
    for warning in result.warnings:
        print(f"formation sweep: warning: {warning}", file=sys.stderr)
    print(result.line(ex.name))
    if result.interrupted:
        print(f"  the finished runs are kept; run the same command to continue ({out})")
        return 130
    return 0


class _Progress:
    """The rich bar (runs done, failed, rate, ETA) on a terminal; one line per run otherwise."""

    def __init__(self, name: str):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.name = name
        self.tty = sys.stderr.isatty()
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[failed]} failed"),
            TextColumn("{task.fields[rate]:.2f} runs/s"),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            TimeElapsedColumn(),
            disable=not self.tty,
        )
        self.task: TaskID | None = None  # the bar's task, from start()
        self.done = self.failed = self.fresh = 0
        self.t0 = 0.0

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def start(self, planned: int, skipped: int, workers: int) -> None:
        import time

        self.t0 = time.perf_counter()
        self.done = skipped
        self.task = self.progress.add_task(
            self.name, total=planned, completed=skipped, failed=0, rate=0.0
        )
        if not self.tty:
            print(
                f"sweep {self.name}: {planned} runs, {skipped} already done, {workers} workers",
                file=sys.stderr,
                flush=True,
            )

    def row(self, row: dict[str, Any], spec) -> None:
        import time

        self.done += 1
        self.fresh += 1
        self.failed += row["status"] != "ok"
        rate = self.fresh / max(time.perf_counter() - self.t0, 1e-9)
        if self.task is not None:
            self.progress.update(self.task, completed=self.done, failed=self.failed, rate=rate)
        if not self.tty:
            total = self.progress.tasks[0].total if self.progress.tasks else "?"
            state = "ok" if row["status"] == "ok" else f"FAILED {row['error']}"
            print(
                f"sweep {self.name}: {self.done}/{total} {spec.label()} {state} ({row['run_time_s']:.2f} s)",
                file=sys.stderr,
                flush=True,
            )


def main(argv: list[str] | None = None) -> int:
    """``python -m formation.sweep.cli ...``: the sweep command alone."""
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    from formation.flags import CommandParser

    parser = argparse.ArgumentParser(prog="formation")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=CommandParser)
    handlers = add_all(sub)
    args = parser.parse_args(["sweep", *(sys.argv[1:] if argv is None else argv)])
    return handlers[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
