"""``formation run --mode processes``: one process for the plant, one per agent.

The launcher is the hub of the peer-to-peer bus (it listens on one loopback
port; every child connects to it and gossip meshes the rest), or, with
``--router``/``[bus] mode = "client"``, every process is a client of a Zenoh
router. It waits until every child is alive and READY (a start-up timeout
names who is missing), starts the run, collects the reports, and stops every
child on success, on failure and on Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.agent import Switch
from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import AliveWatcher
from bus.messages import Control, ControlKind, encode
from bus.procs import Child
from bus.session import (
    BusConfig,
    client_config,
    free_tcp_port,
    hub_config,
    loopback_endpoint,
    member_config,
    open_session,
    publisher,
    wait_matched,
)
from formation.history import RunHistory
from formation.inprocess import RunResult, bus_summary
from formation.scenario import Scenario
from plant.world import Event, WorldStats

log = logging.getLogger("formation.launcher")


class LaunchError(RuntimeError):
    """A distributed run that could not complete; the message says why in one line."""


@dataclass
class LaunchOptions:
    scenario_args: list[str]  # passed to every child: scenario path and overrides
    seed: int
    clock: str = "lockstep"
    router: str | None = None  # client mode through this router endpoint
    record: bool = False
    child_extra: dict[str, list[str]] = field(default_factory=dict)  # role -> extra args
    python: str = sys.executable
    spawn: bool = True  # False: coordinate processes started elsewhere (containers, by hand)
    run_id: str | None = None
    record_path: str | None = None  # a recorder process writes the run's Rerun recording here
    view: bool = False  # ... and streams it to a viewer too


def _children(scenario: Scenario, opts: LaunchOptions, run_id: str, bus_args: list[str]):
    base = [opts.python, "-m", "formation.cli"]
    common = [*opts.scenario_args, "--run-id", run_id, "--seed", str(opts.seed),
              "--clock", opts.clock, *bus_args]  # fmt: skip
    if opts.record:
        common.append("--publish-telemetry")
    roles = {keys.PLANT: [*base, "plant", *common, *opts.child_extra.get(keys.PLANT, [])]}
    for i in range(scenario.n_agents):
        role = keys.agent_role(i)
        roles[role] = [*base, "agent", *common, "--id", str(i), *opts.child_extra.get(role, [])]
    return roles


def run_processes(
    scenario: Scenario,
    opts: LaunchOptions,
    progress: Callable[[int, int], None] | None = None,
    on_session: Callable | None = None,
    on_started: Callable | None = None,
) -> RunResult:
    """Run the scenario as separate processes; returns what the summary needs.

    ``on_session(session, run_id)`` runs once the bus is up (the recorder
    attaches there) and may return an object with ``close()``;
    ``on_started(session, run_id)`` runs right after START (tests inject there).
    """
    run_id = opts.run_id or keys.new_run_id()
    rt = scenario.runtime
    if opts.router:
        own_cfg = client_config(opts.router)
        bus_args = ["--router", opts.router]
    else:
        hub = loopback_endpoint(free_tcp_port())
        own_cfg = hub_config(hub)
        bus_args = ["--connect", hub]
    children: dict[str, Child] = {}
    attached = None
    start = time.perf_counter()
    with open_session(own_cfg) as session:
        control: Fifo[Control] = Fifo()
        sub = Subscription(session, keys.any_control(run_id), control.sink)
        watcher = AliveWatcher(session, run_id)
        pub = publisher(session, keys.control(run_id, keys.LAUNCHER))
        try:
            if on_session is not None:
                attached = on_session(session, run_id)
            roles = _children(scenario, opts, run_id, bus_args)
            if opts.record_path and opts.spawn:
                children[keys.RECORDER] = _start_recorder(opts, run_id, bus_args, rt)
            if opts.spawn:
                for role, argv in roles.items():
                    children[role] = Child(argv)
            _wait_ready(control, list(roles), children, rt.startup_timeout_s)
            wait_matched(pub, rt.startup_timeout_s)
            t_start = time.perf_counter()
            pub.put(encode(Control(ControlKind.START, -2, 0)))
            if on_started is not None:
                on_started(session, run_id)
            reports, gone = _wait_plant(control, children, watcher, scenario, progress)
            pub.put(encode(Control(ControlKind.STOP, -2, scenario.ticks, "finish")))
            reports.update(_wait_agents(control, children, scenario, set(reports)))
            pub.put(encode(Control(ControlKind.STOP, -2, scenario.ticks, "exit")))
            wall = time.perf_counter() - t_start
            _let_exit(children, timeout=10.0)
            malformed_here = sub.snapshot()["rejected"]
        finally:
            if attached is not None:
                attached.close()
            codes = {role: child.stop() for role, child in children.items()}
            sub.close()
            watcher.close()
    result = _assemble(scenario, reports, wall)
    if keys.RECORDER in children:
        result.extra["recording"] = _recording(children[keys.RECORDER], opts, result)
    result.extra["bus"]["malformed"] += malformed_here
    result.extra["bus"]["malformed_at_launcher"] = malformed_here
    result.extra["processes"] = {
        "run_id": run_id,
        "exit_codes": codes,
        "agents_gone": gone,
        "startup_s": t_start - start,
        "router": opts.router,
    }
    return result


def _start_recorder(opts: LaunchOptions, run_id: str, bus_args: list[str], rt) -> Child:
    """The recorder process, subscribed (READY) before the run starts so it misses nothing."""
    endpoint = bus_args[1]
    argv = [opts.python, "-m", "formation.cli", "record", opts.scenario_args[0],
            "--run-id", run_id, "--out", str(opts.record_path), "--connect", endpoint]  # fmt: skip
    argv += ["--view"] if opts.view else []
    env = {"FORMATION_ZENOH_MODE": "client"} if opts.router else None
    child = Child(argv, env=env)
    try:
        child.wait_line("READY recorder", rt.startup_timeout_s)
    except Exception as exc:
        child.stop()
        raise LaunchError(f"the recorder did not start: {exc}") from None
    return child


def _recording(child: Child, opts: LaunchOptions, result: RunResult) -> dict:
    """What the recorder says it logged, against what every process says it sent."""
    report = {}
    for line in reversed(child.output):
        if line.startswith("{"):
            report = json.loads(line)
            break
    sent = result.extra.get("telemetry_sent", {})
    got = report.get("counts", {})
    streams = {}
    for source, per in sent.items():
        for stream, s in per.items():
            r = got.get(source, {}).get(stream, {"batches": 0, "rows": 0})
            streams[f"{source}:{stream}"] = {"sent": s, "received": r}
    complete = all(
        v["sent"] == {k: v["received"].get(k) for k in v["sent"]} for v in streams.values()
    )
    return {
        "path": str(opts.record_path),
        "complete": bool(report) and complete,
        "rows_sent": sum(v["sent"]["rows"] for v in streams.values()),
        "rows_received": sum(v["received"].get("rows", 0) for v in streams.values()),
        "recorder": {k: v for k, v in report.items() if k != "counts"},
        "streams": streams,
        "exit_code": child.proc.returncode,
    }


def _let_exit(children: dict[str, Child], timeout: float) -> None:
    """Give the children the chance to exit by themselves after "exit"."""
    deadline = time.monotonic() + timeout
    for child in children.values():
        try:
            child.proc.wait(max(0.0, deadline - time.monotonic()))
        except Exception:  # noqa: BLE001 - still running: stop() in finally will end it
            pass


def _wait_ready(control: Fifo[Control], roles: list[str], children: dict[str, Child],
                timeout: float) -> set:  # fmt: skip
    want = {keys.control_sender_id(r) if r == keys.PLANT else int(r.split("/")[1]): r
            for r in roles}  # fmt: skip
    ready: set[int] = set()
    deadline = time.monotonic() + timeout
    while set(want) - ready:
        left = deadline - time.monotonic()
        msg = control.wait_for(lambda c: c.kind == ControlKind.READY, max(0.0, min(left, 0.2)))
        if msg is not None:
            ready.add(msg.sender)
            continue
        for role, child in children.items():
            if child.proc.poll() is not None:
                raise LaunchError(f"{role} exited during start-up (code {child.proc.returncode}): "
                                f"{child.tail(3)}")  # fmt: skip
        if left <= 0:
            missing = sorted(want[s] for s in set(want) - ready)
            raise LaunchError(
                f"start-up timeout after {timeout:g} s: not ready: {', '.join(missing)}"
            )
    return ready


def _wait_plant(control, children, watcher, scenario, progress) -> tuple[dict, dict]:
    plant = children.get(keys.PLANT)
    reports: dict[str, dict] = {}
    while True:
        msg = control.get(timeout=0.5)
        if msg is None:
            if plant is not None and plant.proc.poll() is not None:
                raise LaunchError(f"plant exited (code {plant.proc.returncode}) before it finished: "
                                f"{plant.tail(3)}")  # fmt: skip
            if plant is None and keys.PLANT not in watcher.alive():
                raise LaunchError("the plant is gone (its liveliness token disappeared)")
            continue
        if msg.kind == ControlKind.PROGRESS and progress is not None:
            progress(msg.tick, scenario.ticks)
        elif msg.kind == ControlKind.DONE:
            report = json.loads(msg.text)
            reports[report["role"]] = report
            if report["role"] == keys.PLANT:
                gone = {
                    keys.agent_role(int(i)): t for i, t in report.get("agents_gone", {}).items()
                }
                return reports, gone


def _wait_agents(control, children, scenario, have: set, timeout: float = 10.0) -> dict:
    reports: dict[str, dict] = {}
    want = {keys.agent_role(i) for i in range(scenario.n_agents)} - have
    deadline = time.monotonic() + timeout
    while want - set(reports):
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = control.wait_for(lambda c: c.kind == ControlKind.DONE, min(left, 0.2))
        if msg is not None:
            report = json.loads(msg.text)
            reports[report["role"]] = report
            continue
        # A dead agent will not report: stop waiting for it.
        want = {r for r in want if r not in children or children[r].proc.poll() is None}
    return reports


def _assemble(scenario: Scenario, reports: dict[str, dict], wall: float) -> RunResult:
    plant = reports[keys.PLANT]
    n = scenario.n_agents
    ps = plant["samples"]
    m = len(ps["t"])
    history = RunHistory(n)
    agent_reports = [reports.get(keys.agent_role(i)) for i in range(n)]
    cfg = scenario.agents[0]
    for k in range(m):
        slots, errors, forms = [], [], []
        for rep in agent_reports:
            s = rep["samples"] if rep else None
            if s is not None and k < len(s["t"]):
                slots.append(s["slot"][k])
                errors.append(np.nan if s["error"][k] is None else s["error"][k])
                forms.append(s["formation"][k])
            else:
                slots.append([np.nan, np.nan])
                errors.append(np.nan)
                forms.append(-1)
        target = cfg.target_start + cfg.target_velocity * ps["t"][k]
        history.add(ps["t"][k], ps["positions"][k], ps["headings"][k], slots, errors, forms,
                    target, ps["tilt"][k])  # fmt: skip
    stats = WorldStats(
        collisions=plant["collisions"],
        falls=plant["falls"],
        min_clearance=_inf(plant["min_clearance"]),
        min_clearance_obstacle=_inf(plant["min_clearance_obstacle"]),
        min_clearance_robot=_inf(plant["min_clearance_robot"]),
        events=[Event(**e) for e in plant["events"]],
    )
    switches = [
        [Switch(t, f, to) for t, f, to in rep["switches"]] if rep else [] for rep in agent_reports
    ]
    links: dict = {}
    delays: list[float] = []
    seed = scenario.fault_config.seed
    misses = sum(plant["deadline_misses"].values())
    malformed = plant["malformed"]
    for rep in agent_reports:
        if rep:
            links.update(rep["bus"]["links"])
            delays.extend(rep["delays"])
            misses += rep["deadline_misses"]
            malformed += rep["malformed"]
    bus = bus_summary(links, seed, misses, malformed, delays,
                      command_deadline_misses=plant["deadline_misses"],
                      late_commands=plant["late_commands"],
                      share_deadline_misses={r["role"]: r["deadline_misses"]
                                             for r in agent_reports if r})  # fmt: skip
    result = RunResult(
        history=history,
        world_stats=stats,
        final_states=np.array(plant["final_states"]),
        switches=switches,
        ticks=plant["ticks"],
        sim_time=plant["sim_time"],
        wall_time=wall,
        extra={"bus": bus},
    )
    result.extra["telemetry_sent"] = {
        r["role"]: r.get("telemetry_sent", {}) for r in [plant, *agent_reports] if r
    }
    return result


def _inf(v: float | None) -> float:
    return np.inf if v is None else v


def node_bus_config(
    connect: str | None, router: str | None, listen: str | None, scenario
) -> BusConfig:
    """A child's bus configuration from its flags, else the scenario's [bus], else the env."""
    if router:
        return client_config(router)
    if connect:
        return member_config(connect)
    if listen:
        return hub_config(listen)
    return BusConfig.resolve(scenario.bus) if scenario.bus else BusConfig.from_env()
