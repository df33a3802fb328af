"""The ``formation`` command line: run a scenario, a plant or an agent; view and report."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from formation.scenario import CONTROLLERS, ScenarioError, load


def _progress_bar(total_s: float):
    """A rich progress bar: simulated time, ticks per second, real-time factor."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[sim]:>7.2f}/{task.total:.0f} s sim"),
        TextColumn("{task.fields[tps]:>7.0f} ticks/s"),
        TextColumn("{task.fields[rtf]:>6.1f}x real time"),
        TimeElapsedColumn(),
        transient=True,
        disable=not sys.stderr.isatty(),
    )
    return progress


def _add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario", nargs="?", default=None, help="scenario file or name (default: paper)"
    )
    p.add_argument("--mode", choices=("inprocess", "processes"), default="inprocess")
    p.add_argument(
        "--controller", choices=CONTROLLERS, default=None, help="override [controller].motion"
    )
    p.add_argument("--seed", type=int, default=None, help="override scenario.seed")
    p.add_argument("--summary", type=Path, default=None, help="write the summary JSON here")
    p.add_argument("--plots", type=Path, default=None, help="write the figures into this folder")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<name>)")
    p.add_argument("--quiet", action="store_true", help="print only the summary path")


def _run(args: argparse.Namespace) -> int:
    from formation import summary as summary_mod

    scenario = load(args.scenario)
    if args.controller:
        scenario = scenario.with_controller(args.controller)
    seed = scenario.seed if args.seed is None else args.seed
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"{stamp}-{scenario.name}-{scenario.controller}-s{seed}"
    out.mkdir(parents=True, exist_ok=True)

    if args.mode == "inprocess":
        from formation.inprocess import run_inprocess

        progress = _progress_bar(scenario.duration)
        with progress:
            task = progress.add_task(
                scenario.name, total=scenario.duration, sim=0.0, tps=0.0, rtf=0.0
            )
            t0 = time.perf_counter()

            def update(tick: int, ticks: int) -> None:
                wall = max(time.perf_counter() - t0, 1e-9)
                sim = tick * scenario.control_period
                progress.update(task, completed=sim, sim=sim, tps=tick / wall, rtf=sim / wall)

            result = run_inprocess(scenario, seed, progress=update)
        summary = summary_mod.build(scenario, result, "inprocess", seed)
    else:
        raise ScenarioError(
            "--mode processes: the distributed runtime is not available in this build"
        )

    summary_path = args.summary or out / "summary.json"
    summary_mod.write(summary, summary_path)
    result.history.save(out / "history.npz")
    from dashboards.figures import run_figures

    figures = run_figures(result.history.arrays(), summary, scenario, args.plots or out)
    if args.quiet:
        print(summary_path)
    else:
        print(summary_mod.text(summary))
        print(f"  summary: {summary_path}")
        print(f"  figures: {', '.join(str(f) for f in figures)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="formation", description="Distributed cooperative formation control of robot teams."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a scenario and summarise it")
    _add_run_args(run)
    check = sub.add_parser("check", help="validate a scenario file and exit")
    check.add_argument("scenario", nargs="?", default=None)
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            return _run(args)
        if args.command == "check":
            sc = load(args.scenario)
            print(f"{sc.source}: ok ({sc.n_agents} robots, {sc.duration:g} s, {sc.controller})")
            return 0
    except ScenarioError as exc:
        print(f"formation: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formation: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
