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
from formation.inprocess import Detections, plant_tel_tick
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
        self.control_pub.put(
            encode(Control(ControlKind.READY, keys.control_sender_id(self.sender), 0))
        )

    def wait_control(self, kind: ControlKind, timeout: float | None) -> Control | None:
        return self.control_in.wait_for(lambda c: c.kind == kind, timeout)

    def done(self, report: dict, timeout: float) -> None:
        """Report, then stay until the launcher says "exit" (a close does not flush)."""
        text = json.dumps(report)
        self.control_pub.put(
            encode(Control(ControlKind.DONE, keys.control_sender_id(self.sender), 0, text))
        )
        self.control_in.wait_for(lambda c: c.kind == ControlKind.STOP and c.text == "exit", timeout)

    def close(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.watcher.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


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
    commands = CommandBox()
    node.subscribe(keys.any_command(node.run), commands.sink)
    node.on_alive.append(lambda _event: commands.wake())
    sensor_pubs = [publisher(node.session, keys.sensor(node.run, i)) for i in range(n)]
    node.ready(rt.startup_timeout_s)
    for pub in sensor_pubs:
        wait_matched(pub, rt.startup_timeout_s)
    if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
        print("plant: no START from the launcher", file=sys.stderr)
        return 3
    # The launcher saw every READY, but this session's view of who is alive may lag:
    # an agent not yet seen would count as gone from tick 0.
    node.watcher.wait_alive([agent_role(i) for i in range(n)], rt.startup_timeout_s)

    world = World(sc.world)
    obs = world.reset(opts.seed)
    every = sc.agents[0].formation_every
    tel = Telemetrist("plant", node.publish_telemetry) if opts.record else None
    detections = Detections(sc.world.detect_every)
    n_events = 0
    torques = np.zeros((n, 2))
    misses = np.zeros(n, dtype=int)
    gone: dict[int, float] = {}  # agent -> simulated time it was seen gone
    samples = {"t": [], "positions": [], "headings": [], "tilt": []}
    Ts = sc.control_period
    realtime = opts.clock == "realtime"
    now = [0.0]  # simulated time, for live()

    def live() -> set[int]:
        alive = node.watcher.alive()
        for i in range(n):
            if agent_role(i) not in alive:
                gone.setdefault(i, now[0])
        return {i for i in range(n) if i not in gone}

    start = time.perf_counter()
    for tick in range(sc.ticks):
        alive = node.watcher.alive()
        for i in range(n):
            if agent_role(i) not in alive and i not in gone:
                gone[i] = obs.t
                if tel is not None:
                    tm.presence_event(tel, obs.tick, obs.t, agent_role(i), joined=False)
        if tel is not None:
            tm.partition_events(tel, sc.fault_config.partitions, obs.t - Ts, obs.t, obs.tick)
        for i, pub in enumerate(sensor_pubs):
            if i not in gone:
                r = SensorReading(
                    obs.tick, obs.t, i, bool(obs.fallen[i]), obs.states[i], obs.detections[i]
                )
                pub.put(encode(r))
        if tel is not None:
            plant_tel_tick(tel, world, obs, torques, detections)
        if tick % every == 0:
            samples["t"].append(obs.t)
            samples["positions"].append(obs.states[:, :2].tolist())
            samples["headings"].append(obs.states[:, 6].tolist())
            samples["tilt"].append(obs.states[:, 3].tolist())
        if realtime:
            deadline = start + (tick + 1) * Ts / rt.realtime_speed
        else:
            deadline = time.perf_counter() + rt.deadline_s
        now[0] = obs.t
        got = commands.wait(tick, live, deadline, realtime)
        for key, tq in got.items():
            torques[key if key >= 0 else -1 - key] = tq
        for i in range(n):
            if i in gone:
                torques[i] = 0.0  # no brain, no torque: the robot will fall
            elif i not in got:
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
        "late_commands": commands.late,
        "agents_gone": {str(i): t for i, t in gone.items()},
        "malformed": node.malformed(),
        "receive": {s.name: s.snapshot() for s in node.subscriptions},
        "telemetry_sent": tel.sent() if tel is not None else {},
    }
    node.done(report, rt.startup_timeout_s)
    return 0


class CommandBox:
    """Wheel commands by tick, filled on Zenoh's thread.

    The plant waits on one condition per tick, woken when the last live
    agent's command for that tick arrives (not once per command), or when
    someone joins or leaves.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._by_tick: dict[int, dict[int, np.ndarray]] = {}
        self._newest: dict[int, WheelCommand] = {}
        self._tick = -1
        self._need: set[int] = set()
        self.late = 0

    def sink(self, _sender, msg: WheelCommand) -> None:
        with self._cond:
            old = self._newest.get(msg.agent_id)
            if old is None or msg.tick > old.tick:
                self._newest[msg.agent_id] = msg
            if msg.tick < self._tick:
                self.late += 1
                return
            got = self._by_tick.setdefault(msg.tick, {})
            got[msg.agent_id] = msg.torques
            if msg.tick == self._tick and self._need <= set(got):
                self._cond.notify_all()

    def wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def wait(self, tick: int, live, deadline: float, realtime: bool) -> dict[int, np.ndarray]:
        """The commands of ``tick``: lock-step returns once every ``live()`` agent's is in
        (or at the deadline); real time waits for the deadline and adds, for agents that
        missed it, their newest earlier command (late, as a real actuator applies it)."""
        with self._cond:
            self._tick = tick
            for old in [k for k in self._by_tick if k < tick]:
                del self._by_tick[old]
            while True:
                self._need = live()
                got = self._by_tick.get(tick, {})
                left = deadline - time.perf_counter()
                if left <= 0 or (not realtime and self._need <= set(got)):
                    break
                self._cond.wait(min(left, 0.2))
            got = dict(self._by_tick.pop(tick, {}))
            if realtime:
                for i, msg in self._newest.items():
                    if i not in got and msg.tick < tick:
                        got[-1 - i] = msg.torques  # marked late: negative key
            return got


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
    lockstep = opts.clock == "lockstep"
    started = threading.Event()
    finished = threading.Event()
    counters = {"ticks": 0, "share_waits": 0, "share_misses": 0, "errors": 0}
    sensors: Fifo[SensorReading] = Fifo()

    def on_reading(_sender, reading: SensorReading) -> None:
        """Lock-step: the tick runs on the sensor subscriber's own thread, saving the
        hand-over to the main thread (a thread wake-up per tick on a busy machine)."""
        # A reading can overtake this process's own START bookkeeping: wait, never drop.
        if not started.wait(rt.startup_timeout_s * 3) or finished.is_set():
            return
        try:
            tick_once(reading)
        except Exception:
            counters["errors"] += 1
            log.exception("agent %d: tick %d failed", agent_id, reading.tick)
            finished.set()
        if reading.tick >= sc.ticks - 1:
            finished.set()

    node.subscribe(keys.sensor(node.run, agent_id), on_reading if lockstep else sensors.sink)

    def on_share(sender, share) -> None:
        if share.agent_id in neighbours:
            inbox.offer(share)

    node.subscribe(keys.any_share(node.run), on_share)
    node.on_alive.append(lambda _event: inbox.wake())
    cmd_pub = publisher(node.session, keys.command(node.run, agent_id))
    share_pub = publisher(node.session, keys.share(node.run, agent_id))
    tel = Telemetrist(f"agent/{agent_id}", node.publish_telemetry) if opts.record else None
    names = [f.name for f in cfg.formations]
    switches = [0]
    every = cfg.formation_every
    samples = {"t": [], "error": [], "slot": [], "formation": [], "fallen": []}
    neighbour_roles = {agent_role(j): j for j in neighbours}

    def alive_neighbours() -> set[int]:
        return {j for r, j in neighbour_roles.items() if r in node.watcher.alive()}

    def tick_once(reading: SensorReading) -> None:
        if opts.fail_at_tick is not None and reading.tick >= opts.fail_at_tick:
            print(f"agent {agent_id}: failing on purpose at tick {reading.tick}", flush=True)
            import os

            os._exit(17)
        tick = reading.tick
        if lockstep and tick % every == 0 and tick >= every and neighbours:
            counters["share_waits"] += 1
            missing = inbox.wait_raw(neighbours, tick - every, rt.deadline_s, alive_neighbours)
            if missing:
                counters["share_misses"] += 1
                log.warning("agent %d: tick %d: no share from %s in time", agent_id, tick, missing)
        for share in inbox.release(reading.t):
            agent.receive(share)
        cmd, share = agent.step(reading)
        cmd_pub.put(encode(cmd))  # first: the plant is waiting for it
        if share is not None:
            share_pub.put(encode(share))
        counters["ticks"] += 1
        if tick % every == 0:
            tt = agent.telemetry
            samples["t"].append(reading.t)
            samples["error"].append(None if reading.fallen else tt.error)
            samples["slot"].append(tt.slot.tolist())
            samples["formation"].append(agent.formation)
            samples["fallen"].append(reading.fallen)
            if tel is not None:
                tm.agent_protocol(tel, agent, tick, reading.t)
                switches[0] = tm.agent_switches(tel, agent, names, switches[0])
                tm.agent_bus(tel, injector, agent_id, sorted(neighbours), tick, reading.t)
                tm.fault_events(tel, tick, reading.t, inbox.take_faults())

    node.ready(rt.startup_timeout_s)
    wait_matched(cmd_pub, rt.startup_timeout_s)
    if neighbours:
        wait_matched(share_pub, rt.startup_timeout_s)
    if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
        print(f"agent {agent_id}: no START from the launcher", file=sys.stderr)
        return 3
    # Neighbours not yet seen alive would not be waited for at the first barrier.
    node.watcher.wait_alive(list(neighbour_roles), rt.startup_timeout_s)
    started.set()

    stop_seen = threading.Event()

    def stopped() -> bool:
        if node.control_in.wait_for(lambda c: c.kind == ControlKind.STOP, 0) is not None:
            stop_seen.set()
        return stop_seen.is_set()

    if lockstep:
        while not finished.wait(0.2) and not stopped():
            pass  # the ticks run on the sensor thread; this thread only watches for the end
        finished.wait(rt.deadline_s)  # a STOP may overtake the last tick's bookkeeping
    else:
        while True:
            reading = sensors.get(timeout=0.05)
            if reading is None:
                if stopped():
                    break
                continue
            newer = sensors.drain()  # answer the newest reading; the rest are stale
            tick_once(newer[-1] if newer else reading)
    if tel is not None:
        tel.flush()
    if lockstep and not stop_seen.is_set():
        node.wait_control(ControlKind.STOP, rt.startup_timeout_s * 3)
    ticks, share_waits, share_misses = (
        counters["ticks"], counters["share_waits"], counters["share_misses"]
    )  # fmt: skip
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
