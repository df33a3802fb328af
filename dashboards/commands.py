"""The ``formation`` sub-commands of the dashboards: record, view, report.

Each is an ``add_*_parser(subparsers)`` that adds its arguments and a
``cmd_*(args) -> int`` that runs it; ``formation/cli.py`` wires them::

    from dashboards import commands
    handlers = commands.add_all(sub)        # {"record": cmd_record, ...}

:func:`record_run_inprocess` is ``run_inprocess`` with a recorder child
process as its telemetry sink (``formation run --mode inprocess --record
PATH.rrd``). Building the parsers imports neither Rerun nor matplotlib:
the commands import what they use when they run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from bus.keys import new_run_id
from dashboards.pipe_recorder import PipeRecorder, RecorderChild
from dashboards.recorder_process import add_record_parser, cmd_record
from dashboards.recording import recording_summary
from dashboards.signals import install_signal_handlers, restore_signal_handlers
from dashboards.viewer import has_display, open_in_viewer, rerun_executable
from formation.inprocess import RunResult, run_inprocess


# -- record, in process ------------------------------------------------------------------------
def record_run_inprocess(
    scenario: Any,
    seed: int | None,
    rrd_path: str | Path,
    view: bool = False,
    *,
    progress=None,
    run_id: str | None = None,
    child: RecorderChild | None = None,
) -> tuple[RunResult, dict]:
    """``run_inprocess`` recorded by a child process: ``(RunResult, counts)``.

    ``counts`` is what the recorder logged per source and stream;
    ``result.extra["recording"]`` (so the summary) is
    :func:`dashboards.recording.recording_summary`: the path, whether the
    recording is complete, rows sent and received per stream, the file size.
    SIGTERM/SIGINT during the run still leave a finalised file, and so does
    SIGKILL (the child finalises at the end of its pipe). ``child``: a recorder child
    started earlier (:class:`dashboards.pipe_recorder.RecorderChild`), else one is now.
    """
    rid = run_id or new_run_id()
    recorder = PipeRecorder(rrd_path, scenario, rid, view=view, child=child)
    previous = install_signal_handlers(recorder.close)
    try:
        result = run_inprocess(scenario, seed, progress=progress, telemetry=recorder)
    finally:
        report = recorder.close()
        restore_signal_handlers(recorder.close, previous)
    summary = recording_summary(
        rrd_path, result.extra.get("telemetry_sent", {}), report, exit_code=recorder.exit_code
    )
    result.extra["recording"] = {"run_id": rid, **summary, "sink_cpu_s": round(recorder.cpu_s, 4)}
    return result, (report.counts if report is not None else {})


# -- view ------------------------------------------------------------------------------------
def add_view_parser(subparsers: Any) -> argparse.ArgumentParser:
    """``formation view PATH.rrd``."""
    p = subparsers.add_parser("view", help="open a recording in the Rerun viewer")
    p.add_argument(
        "path", type=Path, help="a .rrd recording, or a run folder holding recording.rrd"
    )
    return p


def cmd_view(args: argparse.Namespace) -> int:
    """``formation view PATH``: a recording (or a run folder's) in the viewer, its blueprint."""
    path = Path(args.path)
    if path.is_dir():
        path = path / "recording.rrd"
    if not path.exists():
        print(f"formation view: {path}: no such recording", file=sys.stderr)
        return 2
    if not has_display():
        print(
            f"formation view: no display (DISPLAY/WAYLAND_DISPLAY unset); "
            f"copy {path} to a machine with one and run `rerun {path}`",
            file=sys.stderr,
        )
        return 1
    if rerun_executable() is None:
        print("formation view: the rerun viewer is not installed", file=sys.stderr)
        return 1
    open_in_viewer(path, _blueprint_file(path))
    print(f"formation view: opened {path} in the Rerun viewer")
    return 0


def _blueprint_file(path: Path) -> Path | None:
    """A .rbl next to a recording that carries no blueprint of its own (older files)."""
    import rerun.chunk as rrc  # Rerun: only when a recording is opened

    from dashboards.blueprint import blueprint_for
    from dashboards.report import read_recording
    from dashboards.runinfo import RunInfo

    try:
        if rrc.RrdReader(path).blueprints():
            return None
    except Exception:  # noqa: BLE001 - an unreadable file: let the viewer say why
        return None
    rec = read_recording(path)
    info = RunInfo.from_dict(rec.info())
    if not info.n_robots:
        info = RunInfo(n_robots=len(rec.robots()) or 3, controller="l1")
    out = path.with_suffix(".rbl")
    blueprint_for(info).save("formation", str(out))
    return out


# -- report ----------------------------------------------------------------------------------
def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """``formation report PATH [PATH ...] [--out DIR]``."""
    p = subparsers.add_parser(
        "report",
        help="figures of runs: the paper's Fig. 2/3 (L1 and PID side by side), faults",
        description=(
            "PATH: a recording (.rrd) or a run folder (summary.json, history.npz, "
            "recording.rrd), or a folder of run folders. Writes PNG figures."
        ),
    )
    p.add_argument("paths", nargs="+", type=Path)
    p.add_argument("--out", type=Path, default=None, help="figure folder (default: first PATH's)")
    return p


def cmd_report(args: argparse.Namespace) -> int:
    """``formation report RUN...``: the paper's figures and a table of several runs."""
    from dashboards.report import ReportError, make_report  # matplotlib: only when drawing

    try:
        figures = make_report(args.paths, args.out)
    except ReportError as exc:
        print(f"formation report: {exc}", file=sys.stderr)
        return 2
    for f in figures:
        print(f)
    return 0


def add_all(subparsers: Any) -> dict[str, Any]:
    """Add record, view and report; returns {command: handler}."""
    add_record_parser(subparsers)
    add_view_parser(subparsers)
    add_report_parser(subparsers)
    return {"record": cmd_record, "view": cmd_view, "report": cmd_report}
