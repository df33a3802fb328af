"""The ``formation`` command line.

``run`` runs a scenario (as processes over Zenoh, or in one process) and
summarises it; ``plant`` and ``agent`` are the processes of a distributed
run, for starting by hand; ``check`` validates a scenario file.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

from formation.scenario import CONTROLLERS, Scenario, ScenarioError, load, resolve


class UsageError(ValueError):
    """A flag with an impossible value."""


# -- arguments shared by run, plant and agent ------------------------------------------------
def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "scenario", nargs="?", default=None, help="scenario file or name (default: paper)"
    )
    p.add_argument(
        "--controller", choices=CONTROLLERS, default=None, help="override [controller].motion"
    )
    p.add_argument("--seed", type=int, default=None, help="override scenario.seed")
    p.add_argument("--loss", type=float, default=None, help="loss probability on every agent link")
    p.add_argument("--delay-ms", type=float, default=None, help="delay on every agent link")
    p.add_argument("--jitter-ms", type=float, default=None, help="jitter on every agent link")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                   help="override [runtime].clock")  # fmt: skip


def _scenario_argv(args: argparse.Namespace) -> list[str]:
    """The same scenario and overrides, as flags for a child process."""
    out = [str(resolve(args.scenario).resolve())]
    for flag, value in (("--controller", args.controller), ("--loss", args.loss),
                        ("--delay-ms", args.delay_ms), ("--jitter-ms", args.jitter_ms)):  # fmt: skip
        if value is not None:
            out += [flag, str(value)]
    return out


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    sc = load(args.scenario)
    if args.controller:
        sc = sc.with_controller(args.controller)
    changes = {}
    if args.loss is not None:
        if not 0.0 <= args.loss <= 1.0:
            raise UsageError(f"--loss: must be in [0, 1], got {args.loss}")
        changes["loss"] = args.loss
    for flag, name, value in (("--delay-ms", "delay_s", args.delay_ms),
                              ("--jitter-ms", "jitter_s", args.jitter_ms)):  # fmt: skip
        if value is not None:
            if value < 0:
                raise UsageError(f"{flag}: must be >= 0, got {value}")
            changes[name] = value / 1000.0
    if changes:
        fc = sc.fault_config
        sc = dataclasses.replace(
            sc,
            fault_config=dataclasses.replace(
                fc, default=dataclasses.replace(fc.default, **changes)
            ),
        )
    if args.clock:
        sc = dataclasses.replace(sc, runtime=dataclasses.replace(sc.runtime, clock=args.clock))
    return sc


def _progress():
    """A rich progress bar: simulated time, ticks per second, real-time factor."""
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
    _add_scenario_args(p)
    p.add_argument("--mode", choices=("processes", "inprocess"), default="processes",
                   help="one process per robot and one for the plant (default), or all in one")  # fmt: skip
    p.add_argument("--router", default=None,
                   help="client mode: every process connects to this Zenoh router endpoint")  # fmt: skip
    p.add_argument("--attach", action="store_true",
                   help="start no processes: coordinate a plant and agents started elsewhere")  # fmt: skip
    p.add_argument("--run-id", default=None, help="the run id (default: a new one)")
    p.add_argument("--summary", type=Path, default=None, help="write the summary JSON here")
    p.add_argument("--plots", type=Path, default=None, help="write the figures into this folder")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<name>)")
    p.add_argument("--quiet", action="store_true", help="print only the summary path")
    p.add_argument("--record", type=Path, default=None,
                   help="write the Rerun recording here (default: <run folder>/recording.rrd)")  # fmt: skip
    p.add_argument("--no-record", action="store_true", help="do not record to Rerun")
    p.add_argument("--view", action="store_true", help="also show the recording live in a viewer")


def _run(args: argparse.Namespace) -> int:
    from formation import summary as summary_mod

    scenario = scenario_from_args(args)
    seed = scenario.seed if args.seed is None else args.seed
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or Path("runs") / f"{stamp}-{scenario.name}-{scenario.controller}-s{seed}"
    out.mkdir(parents=True, exist_ok=True)
    record = None if args.no_record else (args.record or out / "recording.rrd")
    progress = _progress()
    with progress:
        task = progress.add_task(scenario.name, total=scenario.ticks, sim=0.0, tps=0.0, rtf=0.0)
        t0 = time.perf_counter()

        def update(tick: int, ticks: int) -> None:
            wall = max(time.perf_counter() - t0, 1e-9)
            sim = tick * scenario.control_period
            progress.update(task, completed=tick, sim=sim, tps=tick / wall, rtf=sim / wall)

        if args.mode == "inprocess":
            clock = None
            if record is None:
                from formation.inprocess import run_inprocess

                result = run_inprocess(scenario, seed, progress=update)
            else:
                from dashboards.commands import record_run_inprocess

                result, _ = record_run_inprocess(scenario, seed, record, args.view, progress=update)
        else:
            from formation.launcher import LaunchOptions, run_processes

            clock = scenario.runtime.clock
            opts = LaunchOptions(
                _scenario_argv(args), seed, clock, router=args.router, spawn=not args.attach,
                run_id=args.run_id, record=record is not None,
                record_path=str(record) if record else None, view=args.view,
            )  # fmt: skip
            result = run_processes(scenario, opts, progress=update)
    summary = summary_mod.build(scenario, result, args.mode, seed, clock=clock)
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
        rec = summary.get("recording")
        if rec:
            state = "complete" if rec.get("complete") else "INCOMPLETE"
            print(f"  recording: {rec['path']} ({state})")
    return 0


# -- formation plant / agent -------------------------------------------------------------------
def _add_node(sub, name: str, help_: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help_)
    _add_scenario_args(p)
    p.add_argument("--run-id", required=True, help="the run this process belongs to")
    p.add_argument("--connect", default=None, help="peer mode: join through this endpoint")
    p.add_argument("--listen", default=None, help="peer mode: be the hub on this endpoint")
    p.add_argument("--router", default=None, help="client mode: connect to this router")
    p.add_argument("--publish-telemetry", action="store_true", help="publish telemetry")
    return p


def _node_options(args: argparse.Namespace, scenario: Scenario):
    from formation.launcher import node_bus_config
    from formation.nodes import NodeOptions

    seed = scenario.seed if args.seed is None else args.seed
    bus = node_bus_config(args.connect, args.router, args.listen, scenario)
    return NodeOptions(args.run_id, bus, seed, scenario.runtime.clock, args.publish_telemetry)


def _plant(args: argparse.Namespace) -> int:
    from formation.nodes import run_plant

    scenario = scenario_from_args(args)
    return run_plant(scenario, _node_options(args, scenario))


def _agent(args: argparse.Namespace) -> int:
    from formation.nodes import run_agent

    scenario = scenario_from_args(args)
    if not 0 <= args.id < scenario.n_agents:
        raise UsageError(
            f"--id: {scenario.source} has robots 0..{scenario.n_agents - 1}, got {args.id}"
        )
    opts = _node_options(args, scenario)
    opts.fail_at_tick = args.fail_at_tick
    return run_agent(scenario, args.id, opts)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation", description="Distributed cooperative formation control of robot teams."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_node(sub, "plant", "run the world plant process of a distributed run")
    agent = _add_node(sub, "agent", "run one robot agent process of a distributed run")
    agent.add_argument("--id", type=int, required=True, help="the robot this agent drives")
    agent.add_argument("--fail-at-tick", type=int, default=None, help=argparse.SUPPRESS)
    check = sub.add_parser("check", help="validate a scenario file and exit")
    check.add_argument("scenario", nargs="?", default=None)
    router = sub.add_parser("router", help="run a Zenoh router (for client-mode deployments)")
    router.add_argument("listen", help="endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    router.add_argument("--lease-ms", type=int, default=1000)
    from dashboards import commands

    parser.set_defaults(dashboard_handlers=commands.add_all(sub))
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    from bus.faults import FaultConfigError
    from bus.session import BusConfigError
    from formation.launcher import LaunchError

    try:
        if args.command == "run":
            return _run(args)
        if args.command == "plant":
            return _plant(args)
        if args.command == "agent":
            return _agent(args)
        if args.command == "router":
            from bus.session import run_router

            run_router(
                args.listen, lease_ms=args.lease_ms, ready=lambda: print("READY", flush=True)
            )
            return 0
        if args.command in args.dashboard_handlers:
            return args.dashboard_handlers[args.command](args)
        if args.command == "check":
            sc = load(args.scenario)
            print(f"{sc.source}: ok ({sc.n_agents} robots, {sc.duration:g} s, {sc.controller})")
            return 0
    except (ScenarioError, UsageError, FaultConfigError, BusConfigError, LaunchError) as exc:
        print(f"formation {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"formation {args.command}: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
