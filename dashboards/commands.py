"""The ``formation`` sub-commands of the dashboards: record, view, report.

Each is an ``add_*_parser(subparsers)`` that adds its arguments and a
``cmd_*(args) -> int`` that runs it; ``formation/cli.py`` wires them::

    from dashboards import commands
    commands.add_record_parser(sub); commands.add_view_parser(sub)
    commands.add_report_parser(sub)
    ...
    if args.command == "record": return commands.cmd_record(args)

:func:`record_run_inprocess` is ``run_inprocess`` with a recorder as its
telemetry sink (``formation run --mode inprocess --record PATH.rrd``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any


# -- record ----------------------------------------------------------------------------------
def add_record_parser(subparsers) -> argparse.ArgumentParser:
    """``formation record SCENARIO --run-id ID --out PATH.rrd [--view]``."""
    p = subparsers.add_parser(
        "record",
        help="record a distributed run's telemetry to a .rrd file until STOP or SIGTERM",
        description=(
            "Subscribe to formation/<run>/telemetry/*, log it to Rerun, and stop on the "
            "launcher's STOP (formation/<run>/control/launcher) or SIGTERM/SIGINT; then "
            "print the counts as one JSON line. Prints 'READY recorder <run>' once subscribed."
        ),
    )
    p.add_argument(
        "scenario", nargs="?", default=None, help="scenario file or name (default: paper)"
    )
    p.add_argument("--run-id", required=True, help="the run to record (bus key namespace)")
    p.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    p.add_argument("--view", action="store_true", help="also stream to a Rerun viewer if possible")
    p.add_argument("--controller", default=None, help="override [controller].motion (blueprint)")
    p.add_argument("--connect", default=None, help="peer mode: the hub endpoint to connect to")
    p.add_argument("--router", default=None, help="client mode through this Zenoh router")
    p.add_argument("--listen", default=None, help="peer mode: be the hub, listening here")
    p.add_argument("--quiet-s", type=float, default=0.3, help="drain until this long silent")
    p.add_argument(
        "--finish-timeout-s", type=float, default=10.0,
        help='after the launcher\'s STOP "finish", wait this long at most for its STOP "exit"',
    )  # fmt: skip
    return p


def cmd_record(args: argparse.Namespace) -> int:
    from bus.session import BusConfig, client_config, hub_config
    from dashboards.recorder import run_recorder_process
    from formation.scenario import ScenarioError, load

    try:
        scenario = load(args.scenario)
        if args.controller:
            scenario = scenario.with_controller(args.controller)
    except ScenarioError as exc:
        print(f"formation record: {exc}", file=sys.stderr)
        return 2
    if args.router:
        cfg = client_config(args.router)
    elif args.connect:  # FORMATION_ZENOH_MODE still applies (client + --connect a router)
        cfg = BusConfig.from_env().merged({"connect": [args.connect]}, "--connect")
    elif args.listen:
        cfg = hub_config(args.listen)
    else:  # the scenario's [bus] table, then FORMATION_ZENOH_* (as the plant and agents)
        cfg = BusConfig.resolve(scenario.bus) if scenario.bus else BusConfig.from_env()

    def ready(line: str) -> None:
        print(line, flush=True)

    result = run_recorder_process(
        scenario, args.run_id, args.out, view=args.view, bus_config=cfg, quiet_s=args.quiet_s,
        finish_timeout_s=args.finish_timeout_s, ready=ready,
    )  # fmt: skip
    print(json.dumps(result), flush=True)
    return 0 if result["errors"] == 0 else 1


def record_run_inprocess(
    scenario,
    seed: int | None,
    rrd_path: str | Path,
    view: bool = False,
    *,
    progress=None,
    run_id: str | None = None,
):
    """``run_inprocess`` with a :class:`Recorder` as its sink: ``(RunResult, counts)``.

    ``counts`` is the recorder's received batches/rows per source and
    stream; ``result.extra["recording"]`` (so the summary) gets the path,
    whether everything sent was logged, and the file size. SIGTERM/SIGINT
    during the run still leave a finalised file.
    """
    from bus.keys import new_run_id
    from dashboards.recorder import Recorder, install_signal_handlers, restore_signal_handlers
    from formation.inprocess import run_inprocess

    rid = run_id or new_run_id()
    recorder = Recorder(rrd_path, scenario, rid, view=view)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = install_signal_handlers(recorder)
    try:
        result = run_inprocess(scenario, seed, progress=progress, telemetry=recorder.on_telemetry)
    finally:
        recorder.close()
        restore_signal_handlers(recorder, previous)
    counts = recorder.counts()
    cmp = recorder.compare(result.extra.get("telemetry_sent", {}))
    result.extra["recording"] = {
        "path": str(rrd_path),
        "run_id": rid,
        "complete": cmp["ok"],
        "missing_batches": sum(s["missing"] for s in cmp["streams"].values()),
        "errors": recorder.stats()["errors"],
        "file_bytes": Path(rrd_path).stat().st_size,
    }
    return result, counts


# -- view ------------------------------------------------------------------------------------
def add_view_parser(subparsers) -> argparse.ArgumentParser:
    """``formation view PATH.rrd``."""
    p = subparsers.add_parser("view", help="open a recording in the Rerun viewer")
    p.add_argument(
        "path", type=Path, help="a .rrd recording, or a run folder holding recording.rrd"
    )
    return p


def cmd_view(args: argparse.Namespace) -> int:
    from dashboards.recorder import has_display, rerun_executable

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
    exe = rerun_executable()
    if exe is None:
        print("formation view: the rerun viewer is not installed", file=sys.stderr)
        return 1
    argv = [exe, str(path)]
    rbl = _blueprint_file(path)
    if rbl is not None:
        argv.append(str(rbl))
    subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the viewer outlives this command
    )
    print(f"formation view: opened {path} in the Rerun viewer")
    return 0


def _blueprint_file(path: Path) -> Path | None:
    """A .rbl next to a recording that carries no blueprint of its own (older files)."""
    import rerun.chunk as rrc

    try:
        if rrc.RrdReader(path).blueprints():
            return None
    except Exception:
        return None
    from dashboards.blueprint import build_blueprint
    from dashboards.report import read_recording

    rec = read_recording(path)
    info = rec.info()
    n = int(info.get("n_robots") or len(rec.robots()) or 3)
    bp = build_blueprint(n, info.get("controller", "l1"))
    out = path.with_suffix(".rbl")
    bp.save("formation", str(out))
    return out


# -- report ----------------------------------------------------------------------------------
def add_report_parser(subparsers) -> argparse.ArgumentParser:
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
    from dashboards.report import ReportError, make_report

    try:
        figures = make_report(args.paths, args.out)
    except ReportError as exc:
        print(f"formation report: {exc}", file=sys.stderr)
        return 2
    for f in figures:
        print(f)
    return 0


def add_all(subparsers) -> dict[str, Any]:
    """Add record, view and report; returns {command: handler}."""
    add_record_parser(subparsers)
    add_view_parser(subparsers)
    add_report_parser(subparsers)
    return {"record": cmd_record, "view": cmd_view, "report": cmd_report}
