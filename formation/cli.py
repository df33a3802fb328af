"""The ``formation`` command line.

``run`` runs a scenario (as processes over Zenoh, or in one process) and
summarises it; ``plant`` and ``agent`` are the processes of a distributed
run, for starting by hand; ``check`` validates a scenario file (with the same
scenario flags, as run would run it); ``router`` runs a Zenoh router. Every
flag that changes the scenario is a dotted-key override of the file
(``--set KEY=VALUE`` in general; an inline table merges, a flag's key set
again by --set is refused), validated like the file and passed on to every
child process. Bad input is one line on stderr and exit code 2, never a
traceback; every output path is checked before a run starts.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

from formation.config import ConfigError
from formation.flags import CommandParser, UsageError, add_scenario_args, scenario_from_args
from formation.run_outputs import FIGURES as FIGURES  # where it was
from formation.run_outputs import RunOutputs, remove_empty_made, run_outputs
from formation.scenario import Scenario


class _NoProgress:
    """What :func:`_progress` returns without a terminal: rich is not even imported."""

    def __enter__(self) -> _NoProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def add_task(self, *args: Any, **kwargs: Any) -> int:
        return 0

    def update(self, *args: Any, **kwargs: Any) -> None:
        return None


def _progress():
    """A rich progress bar on a terminal: simulated time, ticks per second, real-time factor."""
    if not sys.stderr.isatty():
        return _NoProgress()
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[sim]:>7.2f} s sim"),
        TextColumn("{task.fields[tps]:>7.0f} ticks/s"),
        TextColumn("{task.fields[rtf]:>6.1f}x real time"),
        TimeElapsedColumn(),
        transient=True,
        disable=not sys.stderr.isatty(),
    )


# -- formation run ---------------------------------------------------------------------------
def _add_run(sub) -> None:
    p = sub.add_parser("run", help="run a scenario and summarise it")
    add_scenario_args(p)
    p.add_argument("--mode", choices=("processes", "inprocess"), default="processes",
                   help="one process per robot and one for the plant (default), or all in one")  # fmt: skip
    p.add_argument("--router", default=None,
                   help="client mode: every process connects to this Zenoh router endpoint")  # fmt: skip
    p.add_argument("--attach", action="store_true",
                   help="start no processes: coordinate a plant and agents started elsewhere")  # fmt: skip
    p.add_argument("--run-id", default=None,
                   help="the run id of the bus and the recording (default: the one --credentials "
                        "are for, else a new one)")  # fmt: skip
    p.add_argument("--summary", type=Path, default=None, help="write the summary JSON here")
    p.add_argument("--plots", type=Path, default=None, help="write the figures into this folder")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder, refused if it holds an earlier run (default: "
                        "runs/<time>-<scenario>-<controller>-s<seed>)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="print only the summary path")
    p.add_argument("--replace", action="store_true",
                   help="an --out that holds an earlier run: remove that run's summary, history, "
                        "figures and recording (not an attached run's: its recorder writes it) "
                        "and run there")  # fmt: skip
    p.add_argument("--record", type=Path, default=None,
                   help="write the Rerun recording here (default: <run folder>/recording.rrd)")  # fmt: skip
    p.add_argument("--no-record", action="store_true", help="do not record to Rerun")
    p.add_argument("--view", action="store_true", help="also show the recording live in a viewer")
    p.add_argument("--secure", action="store_true",
                   help="mutual TLS and access control with credentials made for the run "
                        "(also FORMATION_ZENOH_SECURE=1; docs/security.md)")  # fmt: skip
    p.add_argument("--credentials", type=Path, default=None,
                   help="secure mode with this credentials folder (formation credentials "
                        "create; also FORMATION_ZENOH_CREDENTIALS with _ROLE=launcher)")  # fmt: skip


def _refuse_contradictions(args: argparse.Namespace) -> None:
    """--no-record with a flag about the recording: one of the two would do nothing."""
    if args.no_record and args.record is not None:
        raise UsageError("--no-record and --record: --record names the recording --no-record "
                         "skips; give one of them")  # fmt: skip
    if args.no_record and args.view:
        raise UsageError("--no-record and --view: there is no recording to view; give one of them")
    if args.attach and (args.record is not None or args.view):
        flag = "--record" if args.record is not None else "--view"
        raise UsageError(f"{flag} and --attach: an attached run's processes were started "
                         "elsewhere, and so is its recorder (formation record --run-id ID "
                         "--out PATH, as docker-compose.yml starts it)")  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    _refuse_contradictions(args)
    scenario = scenario_from_args(args)
    place = _run_place(args, scenario)  # before any folder or child: a refusal leaves nothing
    seed = scenario.seed if args.seed is None else args.seed
    outputs = run_outputs(args, scenario, seed, place.credentials if place else None)
    notices = _in_process_notices(scenario) if args.mode == "inprocess" else []
    for line in notices + [f"warning: {w}" for w in check_warnings(scenario)]:
        print(f"formation run: {line}", file=sys.stderr)  # after every refusal: not before one
    from dashboards.figure_worker import figure_drawer

    # First, so that a child imports matplotlib on the other core while the run is set up and
    # goes on (issue 10's start-up).
    try:
        with figure_drawer() as figure_worker:
            return _run_drawing(args, scenario, seed, figure_worker, place, outputs)
    except Exception:
        remove_empty_made(outputs)
        raise


# The flags that place or secure a run's bus: an in-process run has none.
_BUS_FLAGS = (("--secure", "secure"), ("--credentials", "credentials"), ("--router", "router"),
              ("--attach", "attach"))  # fmt: skip


def _run_place(args: argparse.Namespace, scenario: Scenario):
    """As processes: where they go and whether the run is secure (formation.placement), from
    the flags, the environment and [bus]; --attach refused without a run id the processes
    started elsewhere can have. In process: the bus flags and a realtime clock refused (there
    is no bus, nor a clock)."""
    from formation.placement import run_place

    if args.run_id is not None:
        from bus.keys import check_run

        check_run(args.run_id)
    if args.mode == "processes":
        creds = str(args.credentials) if args.credentials else None
        place = run_place(scenario.bus, router=args.router, secure=args.secure,
                          credentials=creds, run_id=args.run_id)  # fmt: skip
        if args.attach and args.run_id is None and place.credentials_run is None:
            # the launcher would make a new run id, which no process started elsewhere has
            raise UsageError("--attach: give the --run-id the plant and agents were started "
                             "with (or the run's --credentials, which name it)")  # fmt: skip
        return place
    given = [flag for flag, name in _BUS_FLAGS if getattr(args, name) not in (None, False)]
    if args.run_id is not None and args.no_record:
        raise UsageError("--run-id: an in-process run without a recording has no run to name "
                         "(it names the recording's run, and a processes run's bus)")  # fmt: skip
    if given:
        what = "to secure" if given[0] in ("--secure", "--credentials") else "to place"
        raise UsageError(f"{given[0]}: an in-process run has no bus {what}; "
                         "use --mode processes")  # fmt: skip
    if "runtime.clock" in scenario.overrides and scenario.runtime.clock == "realtime":
        # Refused, not honoured: pacing one process by the wall clock would only slow it down;
        # nothing in it can arrive late, which is what a realtime clock tests.
        flag = "--clock realtime" if args.clock else "--set runtime.clock=realtime"
        raise UsageError(f"{flag}: an in-process run is lock-step by construction (no clock "
                         "paces it, no message can be late); use --mode processes")  # fmt: skip
    return None


def _in_process_notices(scenario: Scenario) -> list[str]:
    """What an in-process run does not use, said once: the FORMATION_ZENOH_* variables
    (checked by main), a [bus] table, and [runtime] keys (the clock, deadlines, pacing and
    watchdog of processes; clock = "lockstep" is what it does)."""
    from formation.placement import IN_PROCESS_UNUSED, bus_variables, unused_in_process

    out = []
    bus_table, runtime = unused_in_process(scenario.data)
    unused = bus_variables() + (["the scenario's [bus] table"] if bus_table else [])
    if unused:
        out.append(f"{', '.join(unused)}: not used, {IN_PROCESS_UNUSED['bus']} "
                   "(--mode processes uses them)")  # fmt: skip
    if runtime:
        out.append(f"[runtime] {', '.join(runtime)}: not used, {IN_PROCESS_UNUSED['runtime']} "
                   "(--mode processes uses them)")  # fmt: skip
    return out


def _run_drawing(args: argparse.Namespace, scenario: Scenario, seed: int, figure_worker, place,
                 outputs: RunOutputs) -> int:  # fmt: skip
    """``formation run`` with ``figure_worker`` started: the run, its summary and figures."""
    from formation import summary as summary_mod
    from formation.result import interruption_of

    progress = _progress()
    try:
        with progress:
            result, clock = _run_with_progress(args, scenario, seed, outputs.record, outputs.out,
                                               progress, place)  # fmt: skip
        return _finish(args, scenario, seed, result, clock, outputs, figure_worker)
    except KeyboardInterrupt as exc:
        stop = interruption_of(exc)
        partial = None if stop is None else stop.partial
        if stop is None or partial is None:
            raise
        summary = summary_mod.build(scenario, partial, args.mode, seed,
                                    clock=scenario.runtime.clock if args.mode != "inprocess" else None)  # fmt: skip
        summary["interrupted"] = stop.account
        if outputs.record is not None:
            summary.setdefault("recording", {"path": str(outputs.record)})
        summary_mod.write(summary, outputs.summary)
        partial.history.save(outputs.out / "history.npz")
        print(f"formation run: {stop.account}; partial summary: {outputs.summary}",
              file=sys.stderr)  # fmt: skip
        return 130


def _finish(args: argparse.Namespace, scenario: Scenario, seed: int, result, clock,
            outputs: RunOutputs, figure_worker) -> int:  # fmt: skip
    """Summary, history and figures of a finished run; the summary printed."""
    from formation import summary as summary_mod

    summary = summary_mod.build(scenario, result, args.mode, seed, clock=clock)
    summary_mod.write(summary, outputs.summary)
    result.history.save(outputs.out / "history.npz")
    figures = figure_worker.draw(result.history.arrays(), summary, scenario, outputs.plots)
    if args.quiet:
        print(outputs.summary)
    else:
        print(summary_mod.text(summary))
        print(f"  summary: {outputs.summary}")
        print(f"  figures: {', '.join(str(f) for f in figures)}")
        rec = summary.get("recording")
        if rec:
            state = "complete" if rec.get("complete") else "INCOMPLETE"
            if rec.get("unchecked"):  # a life killed before it could say what it sent
                state += f"; not checked: {', '.join(rec['unchecked'])} (killed before it reported)"
            print(f"  recording: {rec['path']} ({state})")
    return 0


def _run_with_progress(args, scenario: Scenario, seed: int, record: Path | None, out: Path,
                       progress, place=None):  # fmt: skip
    """The run itself, in process or as processes, reporting to ``progress``."""
    task = progress.add_task(scenario.name, total=scenario.ticks, sim=0.0, tps=0.0, rtf=0.0)
    t0 = time.perf_counter()

    def update(tick: int, ticks: int) -> None:
        wall = max(time.perf_counter() - t0, 1e-9)
        sim = tick * scenario.control_period
        progress.update(task, completed=tick, sim=sim, tps=tick / wall, rtf=sim / wall)

    if args.mode == "inprocess":
        if record is None:
            from formation.inprocess import run_inprocess

            return run_inprocess(scenario, seed, progress=update), None
        from dashboards.commands import record_run_inprocess

        result, _ = record_run_inprocess(scenario, seed, record, args.view, progress=update,
                                         run_id=args.run_id,
                                         child=getattr(args, "recorder_child", None))  # fmt: skip
        return result, None
    from formation.launcher import LaunchOptions, run_processes, scenario_args

    opts = LaunchOptions(
        scenario_args(scenario), seed, scenario.runtime.clock, router=args.router,
        spawn=not args.attach, run_id=args.run_id, record=record is not None,
        record_path=str(record) if record else None, view=args.view, secure=args.secure,
        credentials=str(args.credentials) if args.credentials else None, credentials_dir=str(out),
        place=place,
    )  # fmt: skip
    return run_processes(scenario, opts, progress=update), scenario.runtime.clock


# -- formation plant / agent -------------------------------------------------------------------
def _add_node(sub, name: str, help_: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_)
    add_scenario_args(p)
    p.add_argument("--run-id", default=None,
                   help="the run this process belongs to (default: the credentials' run)")  # fmt: skip
    p.add_argument("--connect", default=None, help="peer mode: join through this endpoint")
    p.add_argument("--listen", default=None, help="peer mode: be the hub on this endpoint")
    p.add_argument("--router", default=None, help="client mode: connect to this router")
    p.add_argument("--publish-telemetry", action="store_true", help="publish telemetry")
    p.add_argument("--credentials", type=Path, default=None,
                   help="secure mode: the run's credentials folder")  # fmt: skip
    return p


def _node_options(args: argparse.Namespace, scenario: Scenario):
    from bus.keys import check_run
    from bus.topology import process_config, run_of
    from formation.nodes import NodeOptions

    if args.run_id is not None:
        check_run(args.run_id)
    seed = scenario.seed if args.seed is None else args.seed
    role = "plant" if args.command == "plant" else f"agent/{args.id}"
    creds = str(args.credentials.resolve()) if args.credentials else None
    bus = process_config(args.connect, args.router, args.listen, scenario.bus, creds, role,
                         run_id=args.run_id)  # fmt: skip
    run_id = run_of(args.run_id, bus)  # --run-id, else the one the credentials are for
    return NodeOptions(run_id, bus, seed, scenario.runtime.clock, args.publish_telemetry)


def _plant(args: argparse.Namespace) -> int:
    from formation.plant_node import run_plant

    scenario = scenario_from_args(args)
    return run_plant(scenario, _node_options(args, scenario))


def _agent(args: argparse.Namespace) -> int:
    from formation.agent_node import run_agent

    scenario = scenario_from_args(args)
    if not 0 <= args.id < scenario.n_agents:
        raise UsageError(
            f"--id: {scenario.source} has robots 0..{scenario.n_agents - 1}, got {args.id}"
        )
    opts = _node_options(args, scenario)
    opts.incarnation = args.incarnation
    opts.joined_tick = args.joined_tick
    opts.journal = args.journal.resolve() if args.journal else None
    if args.peers is not None:
        try:
            opts.peers = tuple(int(j) for j in args.peers.split(",") if j)
        except ValueError:
            raise UsageError(f"--peers: expected agent ids, got {args.peers!r}") from None
    if not 0 <= args.joined_tick < scenario.ticks or args.incarnation < 0:
        raise UsageError("--joined-tick/--incarnation: outside the run")
    return run_agent(scenario, args.id, opts)


def _check(args: argparse.Namespace) -> int:
    sc = scenario_from_args(args)  # with run's flags and --set: what run would run
    for warning in check_warnings(sc):
        print(f"{sc.source}: warning: {warning}")
    print(f"{sc.source}: ok ({sc.n_agents} robots, {sc.duration:g} s, {sc.controller}; "
          f"{switching_text(sc)})")  # fmt: skip
    return 0


def switching_text(sc: Scenario) -> str:
    """What the team does when obstacles are detected, as [switching] resolved for its size."""
    cfg = sc.agents[0]
    ref, avoid = cfg.formations[cfg.reference_formation], cfg.formations[cfg.avoid_formation]
    if avoid is ref:
        return f"keeps its {ref.name} near obstacles"
    return f"switches from {ref.name} to {avoid.name} near obstacles"


def check_warnings(sc: Scenario) -> list[str]:
    """What is legal but probably not meant: robots that start overlapping each other, an
    obstacle (where a moving one is at t = 0) or a wall; a moving obstacle's path that
    crosses a robot's start is not warned about (it moves); then formation.scenario.warnings'
    (formations too tight to hold, starts past the fall angle, share delays that do nothing)."""
    import numpy as np

    from formation.scenario.warnings import scenario_warnings
    from model.geometry import point_segment_distance

    w = sc.world
    out = []
    pos, r = w.initial_positions, w.robot_radii
    walls = np.asarray(w.walls, dtype=float).reshape(-1, 4)
    thick = np.asarray(w.wall_thickness, dtype=float).reshape(-1)
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            gap = float(np.hypot(*(pos[i] - pos[j])) - r[i] - r[j])
            if gap < 0:
                out.append(f"robots {i} and {j} start overlapping ({-gap:.2f} m)")
        for k, (x, y, ro) in enumerate(w.obstacles):
            gap = float(np.hypot(pos[i][0] - x, pos[i][1] - y) - r[i] - ro)
            if gap < 0:
                out.append(f"robot {i} starts inside obstacle {k} ({-gap:.2f} m)")
        for k, ((x1, y1, x2, y2), th) in enumerate(zip(walls, thick)):
            d = point_segment_distance(float(pos[i][0]), float(pos[i][1]), x1, y1, x2, y2)
            gap = d - float(r[i]) - th / 2
            if gap < 0:
                out.append(f"robot {i} starts inside wall {k} ({-gap:.2f} m)")
    return out + scenario_warnings(sc)


def build_parser(everything: bool = True) -> argparse.ArgumentParser:
    """The ``formation`` command line; without ``everything``, not the dashboard and sweep
    commands (a plant or agent process need not import them: 0.1 s of its start-up)."""
    parser = argparse.ArgumentParser(
        prog="formation", description="Distributed cooperative formation control of robot teams."
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=CommandParser)
    _add_run(sub)
    _add_node(sub, "plant", "run the world plant process of a distributed run")
    agent = _add_node(sub, "agent", "run one robot agent process of a distributed run")
    agent.add_argument("--id", type=int, required=True, help="the robot this agent drives")
    agent.add_argument("--incarnation", type=int, default=0, help=argparse.SUPPRESS)
    agent.add_argument("--joined-tick", type=int, default=0, help=argparse.SUPPRESS)
    agent.add_argument("--journal", type=Path, default=None, help=argparse.SUPPRESS)
    agent.add_argument("--peers", default=None, help=argparse.SUPPRESS)
    check = sub.add_parser("check", help="validate a scenario file (with run's scenario flags "
                           "and --set, as run would run it) and exit")  # fmt: skip
    add_scenario_args(check)
    router = sub.add_parser("router", help="run a Zenoh router (for client-mode deployments)")
    router.add_argument("listen", help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    router.add_argument("--lease-ms", type=int, default=None,
                        help="its link lease (default: FORMATION_ZENOH_LEASE_MS, else 1000)")  # fmt: skip
    cred = sub.add_parser("credentials", add_help=False,
                          help="make or check the credentials of a secure run (docs/security.md)")  # fmt: skip
    cred.add_argument("rest", nargs=argparse.REMAINDER)
    router.add_argument("--credentials", type=Path, default=None,
                        help="secure router: the run's credentials folder (role router)")  # fmt: skip
    if not everything:
        parser.set_defaults(dashboard_handlers={})
        return parser
    from dashboards import commands
    from formation.sweep import cli as sweep_cli

    parser.set_defaults(dashboard_handlers={**commands.add_all(sub), **sweep_cli.add_all(sub)})
    return parser


def _as_own_process(argv: list[str] | None) -> None:
    """What a command run as a process of its own (``argv`` None: the command line) may
    skip: a recorder declines pandas (:func:`dashboards.rrd.decline_pandas`)."""
    if argv is None and sys.argv[1:2] == ["record"]:
        from dashboards.rrd import decline_pandas

        decline_pandas()


def _records_in_process(argv: list[str]) -> bool:
    """Whether the command line looks like ``formation run --mode inprocess`` recording (the
    default): its recorder child is then started before anything else (see
    :func:`_early_recorder`). A guess from the words alone: one that errs only starts the
    child later (as it would be anyway) or stops one nothing took."""
    words = argv[1:]
    inprocess = "--mode=inprocess" in words or any(
        a == "--mode" and b == "inprocess" for a, b in zip(words, words[1:])
    )
    skip = any(w.startswith("--no-r") or w in ("-h", "--help", "--attach") for w in words)
    return argv[:1] == ["run"] and inprocess and not skip


def _early_recorder(argv: list[str]):
    """The recorder child of ``formation run --mode inprocess``, started first: it imports
    Rerun (0.6-0.8 s) while this process imports, loads the scenario and sets up the run,
    instead of after (:class:`dashboards.pipe_recorder.RecorderChild`; None if not such a
    command, or if it cannot start: the recorder then starts its own)."""
    if not _records_in_process(argv):
        return None
    from dashboards.pipe_recorder import RecorderChild

    try:
        return RecorderChild()
    except OSError:
        return None


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    _as_own_process(argv)
    argv = sys.argv[1:] if argv is None else argv
    child = _early_recorder(argv)
    try:
        return _main(argv, child)
    finally:
        if child is not None:
            child.close()  # one no recording took (a refusal, Ctrl-C, no recording): stopped


def _main(argv: list[str], child) -> int:
    """``main`` with the early recorder child (or None), given to the run as
    ``args.recorder_child``."""
    if argv[:1] == ["credentials"]:
        # bus.security parses its own arguments: argparse's REMAINDER would keep a leading -h
        args = argparse.Namespace(command="credentials", rest=argv[1:], dashboard_handlers={})
    else:
        args = build_parser(everything=argv[:1] not in (["plant"], ["agent"])).parse_args(argv)
        args.recorder_child = child
    from bus.keys import BusKeyError
    from bus.security import CredentialsError
    from bus.session import BusConfigError
    from dashboards.rrd import RecordingPathError
    from formation.launcher import LaunchError
    from formation.nodes import NodeError

    try:
        if args.command in ("plant", "agent", "record", "check") or (
            args.command == "run" and args.mode == "inprocess"
        ):
            from bus.session import BusConfig

            BusConfig.from_env()  # a bad FORMATION_ZENOH_* variable is an error, never ignored
        # (formation run as processes: formation.placement reads them with its flags and the
        # scenario's [bus], which a tls/ LISTEN with --secure needs; formation router: bus.router)
        if args.command == "run":
            return _run(args)
        if args.command == "plant":
            return _plant(args)
        if args.command == "agent":
            return _agent(args)
        if args.command == "credentials":
            from bus.security import main as credentials_main

            return credentials_main(args.rest)
        if args.command == "router":
            from bus.router import run_router
            from bus.topology import credentials_of

            creds = credentials_of(None, "router", args.credentials)  # or the environment's
            run_router(args.listen, lease_ms=args.lease_ms, credentials=creds,
                       ready=lambda: print("READY", flush=True))  # fmt: skip
            return 0
        if args.command in args.dashboard_handlers:
            return args.dashboard_handlers[args.command](args)
        if args.command == "check":
            return _check(args)
    except (ConfigError, UsageError, BusConfigError, BusKeyError, LaunchError, NodeError,
            CredentialsError, RecordingPathError) as exc:  # fmt: skip
        print(f"formation {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"formation {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the one place a surprise becomes one line
        if type(exc).__module__.startswith("zenoh") or type(exc).__name__ == "ZError":
            why = str(exc).split(" at /", 1)[0].strip()  # Zenoh appends its source location
            print(f"formation {args.command}: the bus refused: {why}", file=sys.stderr)
            return 2
        raise
    return 1


if __name__ == "__main__":
    sys.exit(main())
