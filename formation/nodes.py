"""The two kinds of process of a distributed run: the world plant and one robot agent.

Each opens one Zenoh session, declares its subscribers and a liveliness
token, says READY on its control key, waits for START, runs, and reports
DONE (a JSON text) before it exits on the launcher's STOP. Either can be
started by hand (``formation plant ...``, ``formation agent ...``) on another
machine; the bus configuration comes from the scenario's [bus] table, the
``FORMATION_ZENOH_*`` environment variables or the flags.

Clocks:

* lock-step: the plant owns simulated time and advances a tick when every
  live agent's command for it has arrived, or after ``deadline_s`` (then it
  holds the last command and counts a miss). An agent runs its protocol at
  tick k once it holds every live neighbour's share of tick k - protocol
  period (or after the deadline). Reproducible, and equal to the in-process
  run bit for bit.
* real time: the plant paces ticks by the wall clock and never waits; an
  agent answers the newest reading it has with the shares that have arrived.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from agents.agent import RobotAgent
from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.faults import FaultInjector
from bus.liveliness import AliveWatcher, declare_alive
from bus.messages import Control, ControlKind, SensorReading, Telemetry, WheelCommand, encode
from bus.session import BusConfig, open_session, publisher, wait_matched
from formation import telemetry as tm
from formation.inprocess import Detections
from formation.links import ShareInbox
from formation.scenario import Scenario
from formation.telemetry import Telemetrist
from plant.world import World

log = logging.getLogger("formation.nodes")

PLANT_ROLE = keys.PLANT
LAUNCHER = keys.LAUNCHER


def agent_role(i: int) -> str:
    return keys.agent_role(i)


@dataclass
class NodeOptions:
    run_id: str
    bus: BusConfig
    seed: int
    clock: str = "lockstep"
    record: bool = False  # publish telemetry for a recorder
    fail_at_tick: int | None = None  # tests: an agent that crashes at this tick
    extra: dict = field(default_factory=dict)


class Node:
    """What both processes share: the session, control traffic, liveliness."""

    def __init__(self, scenario: Scenario, opts: NodeOptions, role: str, sender: str | int):
        self.scenario = scenario
        self.opts = opts
        self.run = opts.run_id
        self.role = role
        self.sender = sender
        self.session = open_session(opts.bus)
        self.control_in: Fifo[Control] = Fifo()
        self.subscriptions: list[Subscription] = []
        self.subscribe(keys.control(self.run, LAUNCHER), self.control_in.sink)
        self.control_pub = publisher(self.session, keys.control(self.run, sender))
        self.telemetry_pub = None
        if opts.record:
            # Reliable for lock-step: the recording must hold every sample.
            self.telemetry_pub = publisher(
                self.session, keys.telemetry(self.run, sender), reliable=opts.clock == "lockstep"
            )
        self.on_alive: list = []  # called (on Zenoh's thread) when someone joins or leaves
        self.watcher = AliveWatcher(
            self.session, self.run, on_event=lambda e: [f(e) for f in self.on_alive]
        )
        self.token = None

    def subscribe(self, key: str, sink, **kw) -> Subscription:
        sub = Subscription(self.session, key, sink, **kw)
        self.subscriptions.append(sub)
        return sub

    def malformed(self) -> int:
        return sum(s.snapshot()["rejected"] for s in self.subscriptions)

    def publish_telemetry(self, msg: Telemetry) -> None:
        if self.telemetry_pub is not None:
            self.telemetry_pub.put(encode(msg))

    def ready(self, timeout: float) -> None:
        """Declare liveliness, wait to be heard by the launcher, say READY."""
        self.token = declare_alive(self.session, self.run, self.role)
        wait_matched(self.control_pub, timeout)
        self.control_pub.put(encode(Control(ControlKind.READY, _sender_id(self.sender), 0)))

    def wait_control(self, kind: ControlKind, timeout: float | None) -> Control | None:
        return self.control_in.wait_for(lambda c: c.kind == kind, timeout)

    def done(self, report: dict, timeout: float) -> None:
        """Report, then stay until the launcher says "exit" (a close does not flush)."""
        text = json.dumps(report)
        self.control_pub.put(encode(Control(ControlKind.DONE, _sender_id(self.sender), 0, text)))
        self.control_in.wait_for(lambda c: c.kind == ControlKind.STOP and c.text == "exit", timeout)

    def close(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.watcher.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


def _sender_id(sender: str | int) -> int:
    return sender if isinstance(sender, int) else keys.control_sender_id(sender)


# -- the plant -----------------------------------------------------------------------------
def run_plant(scenario: Scenario, opts: NodeOptions) -> int:
    node = Node(scenario, opts, PLANT_ROLE, PLANT_ROLE)
    try:
        return _plant(node)
    finally:
        node.close()


def _plant(node: Node) -> int:
    sc, opts = node.scenario, node.opts
    rt = sc.runtime
    n = sc.n_agents
    commands: Fifo[WheelCommand] = Fifo()
    node.subscribe(keys.any_command(node.run), commands.sink)
    sensor_pubs = [publisher(node.session, keys.sensor(node.run, i)) for i in range(n)]
    node.ready(rt.startup_timeout_s)
    for pub in sensor_pubs:
        wait_matched(pub, rt.startup_timeout_s)
    if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
        print("plant: no START from the launcher", file=sys.stderr)
        return 3

    world = World(sc.world)
    obs = world.reset(opts.seed)
    every = sc.agents[0].formation_every
    tel = Telemetrist("plant", node.publish_telemetry) if opts.record else None
    detections = Detections(sc.world.detect_every)
    n_events = 0
    torques = np.zeros((n, 2))
    misses = np.zeros(n, dtype=int)
    late = 0
    gone: dict[int, float] = {}  # agent -> simulated time it was seen gone
    samples = {"t": [], "positions": [], "headings": [], "tilt": []}
    Ts = sc.control_period
    realtime = opts.clock == "realtime"
    start = time.perf_counter()
    for tick in range(sc.ticks):
        alive = node.watcher.alive()
        for i in range(n):
            if agent_role(i) not in alive and i not in gone:
                gone[i] = obs.t
        for i, pub in enumerate(sensor_pubs):
            if i not in gone:
                r = SensorReading(
                    obs.tick, obs.t, i, bool(obs.fallen[i]), obs.states[i], obs.detections[i]
                )
                pub.put(encode(r))
        if tel is not None:
            c_obs, c_rob = world.clearances()
            tm.plant_tick(tel, obs, torques, world.stats, c_obs, c_rob)
            new, dist = detections.update(obs)
            if new:
                tm.detection_events(tel, obs.tick, obs.t, new, dist)
        if tick % every == 0:
            samples["t"].append(obs.t)
            samples["positions"].append(obs.states[:, :2].tolist())
            samples["headings"].append(obs.states[:, 6].tolist())
            samples["tilt"].append(obs.states[:, 3].tolist())
        if realtime:
            deadline = start + (tick + 1) * Ts / rt.realtime_speed
        else:
            deadline = time.perf_counter() + rt.deadline_s
        got = _collect_commands(commands, tick, n, gone, node, deadline, realtime, torques)
        late += got["late"]
        for i in range(n):
            if i in gone:
                torques[i] = 0.0  # no brain, no torque: the robot will fall
            elif i not in got["ids"]:
                misses[i] += 1
                if misses[i] <= 5 or misses[i] % 1000 == 0:
                    log.warning("plant: tick %d: no command from agent %d in time", tick, i)
        obs = world.step(torques)
        if tick % 200 == 0:
            node.control_pub.put(encode(Control(ControlKind.PROGRESS, -1, tick)))
        if tel is not None:
            ev = world.stats.events
            tm.plant_events(tel, ev[n_events:])
            n_events = len(ev)
    wall = time.perf_counter() - start
    if tel is not None:
        tel.flush()
    stats = world.stats
    report = {
        "role": "plant",
        "ticks": sc.ticks,
        "sim_time": obs.t,
        "wall_time": wall,
        "final_states": obs.states.tolist(),
        "collisions": stats.collisions,
        "falls": stats.falls,
        "min_clearance": _num(stats.min_clearance),
        "min_clearance_obstacle": _num(stats.min_clearance_obstacle),
        "min_clearance_robot": _num(stats.min_clearance_robot),
        "events": [ev.__dict__ for ev in stats.events],
        "samples": samples,
        "deadline_misses": {str(i): int(m) for i, m in enumerate(misses)},
        "late_commands": late,
        "agents_gone": {str(i): t for i, t in gone.items()},
        "malformed": node.malformed(),
        "receive": {s.name: s.snapshot() for s in node.subscriptions},
        "telemetry_sent": tel.sent() if tel is not None else {},
    }
    node.done(report, rt.startup_timeout_s)
    return 0


def _collect_commands(commands, tick, n, gone, node, deadline, realtime, torques) -> dict:
    """Commands of ``tick`` from every live agent, until the deadline."""
    ids: set[int] = set()
    late = 0
    while True:
        live = {i for i in range(n) if i not in gone}
        if not realtime and live <= ids:
            break
        left = deadline - time.perf_counter()
        if left <= 0:
            break
        msg = commands.get(timeout=min(left, 0.05))
        if msg is None:
            alive = node.watcher.alive()
            for i in live:
                if agent_role(i) not in alive:
                    gone.setdefault(i, tick * node.scenario.control_period)
            continue
        if msg.tick == tick:
            ids.add(msg.agent_id)
            torques[msg.agent_id] = msg.torques
        elif realtime and msg.tick < tick:
            # Late but the newest this agent sent: a real actuator applies it now.
            torques[msg.agent_id] = msg.torques
            late += 1
        else:
            late += 1
    return {"ids": ids, "late": late}


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


# -- an agent -------------------------------------------------------------------------------
def run_agent(scenario: Scenario, agent_id: int, opts: NodeOptions) -> int:
    node = Node(scenario, opts, agent_role(agent_id), agent_id)
    try:
        return _agent(node, agent_id)
    finally:
        node.close()


def _agent(node: Node, agent_id: int) -> int:
    sc, opts = node.scenario, node.opts
    rt = sc.runtime
    cfg = sc.agents[agent_id]
    agent = RobotAgent(cfg)
    injector = FaultInjector(sc.fault_config)
    inbox = ShareInbox(agent_id, injector, sc.control_period)
    neighbours = set(agent.neighbours)
    sensors: Fifo[SensorReading] = Fifo()
    node.subscribe(keys.sensor(node.run, agent_id), sensors.sink)

    def on_share(sender, share) -> None:
        if share.agent_id in neighbours:
            inbox.offer(share)

    node.subscribe(keys.any_share(node.run), on_share)
    node.on_alive.append(lambda _event: inbox.wake())
    cmd_pub = publisher(node.session, keys.command(node.run, agent_id))
    share_pub = publisher(node.session, keys.share(node.run, agent_id))
    node.ready(rt.startup_timeout_s)
    wait_matched(cmd_pub, rt.startup_timeout_s)
    if neighbours:
        wait_matched(share_pub, rt.startup_timeout_s)
    if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
        print(f"agent {agent_id}: no START from the launcher", file=sys.stderr)
        return 3

    tel = Telemetrist(f"agent/{agent_id}", node.publish_telemetry) if opts.record else None
    names = [f.name for f in cfg.formations]
    switch_count = 0
    every = cfg.formation_every
    lockstep = opts.clock == "lockstep"
    samples = {"t": [], "error": [], "slot": [], "formation": [], "fallen": []}
    share_waits = 0
    share_misses = 0
    ticks = 0
    stop = threading.Event()
    neighbour_roles = {agent_role(j): j for j in neighbours}

    def alive_neighbours() -> set[int]:
        return {j for r, j in neighbour_roles.items() if r in node.watcher.alive()}

    while not stop.is_set():
        reading = sensors.get(timeout=0.05)
        if reading is None:
            ctl = node.control_in.wait_for(lambda c: c.kind == ControlKind.STOP, 0)
            if ctl is not None:
                stop.set()
            continue
        if not lockstep:
            newer = sensors.drain()  # answer the newest reading; the rest are stale
            if newer:
                reading = newer[-1]
        if opts.fail_at_tick is not None and reading.tick >= opts.fail_at_tick:
            print(f"agent {agent_id}: failing on purpose at tick {reading.tick}", flush=True)
            import os

            os._exit(17)
        tick = reading.tick
        if lockstep and tick % every == 0 and tick >= every and neighbours:
            share_waits += 1
            missing = inbox.wait_raw(neighbours, tick - every, rt.deadline_s, alive_neighbours)
            if missing:
                share_misses += 1
                log.warning("agent %d: tick %d: no share from %s in time", agent_id, tick, missing)
        for share in inbox.release(reading.t):
            agent.receive(share)
        cmd, share = agent.step(reading)
        cmd_pub.put(encode(cmd))  # first: the plant is waiting for it
        if share is not None:
            share_pub.put(encode(share))
        ticks += 1
        if tick % every == 0:
            tt = agent.telemetry
            samples["t"].append(reading.t)
            samples["error"].append(None if reading.fallen else tt.error)
            samples["slot"].append(tt.slot.tolist())
            samples["formation"].append(agent.formation)
            samples["fallen"].append(reading.fallen)
            if tel is not None:
                tm.agent_protocol(tel, agent, tick, reading.t)
                switch_count = tm.agent_switches(tel, agent, names, switch_count)
        if tick == sc.ticks - 1 and lockstep:
            break
    if tel is not None:
        tel.flush()
    if lockstep:
        node.wait_control(ControlKind.STOP, rt.startup_timeout_s * 3)
    report = {
        "role": agent_role(agent_id),
        "id": agent_id,
        "ticks": ticks,
        "switches": [[s.t, s.from_formation, s.to_formation] for s in agent.switches],
        "samples": samples,
        "bus": injector.to_dict(),
        "delays": [x for st in injector.all_stats().values() for x in st.delays],
        "share_waits": share_waits,
        "deadline_misses": share_misses,
        "malformed": node.malformed(),
        "receive": {s.name: s.snapshot() for s in node.subscriptions},
        "neighbours_gone": sorted(
            e.role for e in node.watcher.events() if not e.joined and e.role in neighbour_roles
        ),
        "telemetry_sent": tel.sent() if tel is not None else {},
    }
    node.done(report, rt.startup_timeout_s)
    return 0
