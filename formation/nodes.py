"""The two kinds of process of a distributed run: the world plant and one robot agent.

Each opens one Zenoh session, declares its subscribers and a liveliness
token, says READY on its control key, waits for START, runs the one tick loop
(:mod:`formation.loop`) and reports DONE (a typed report,
:mod:`formation.reports`) before it exits on the launcher's STOP. Either can
be started by hand (``formation plant ...``, ``formation agent ...``) on
another machine. A process whose launcher disappears (its liveliness token
goes) stops on its own.

Clocks:

* lock-step: the plant owns simulated time. At tick k it hands out the
  readings and waits until every member agent's command for tick k has
  arrived (or its liveliness is gone, or ``deadline_s`` passed: then that agent
  is taken out of the roster, counted, and its robot's firmware takes over
  after ``firmware.timeout_s``). A reading is sent again every
  ``RESEND_S`` while its command is missing, so a process that lost its link
  for a moment catches up. An agent runs tick k once it holds the shares of
  the previous protocol tick from every neighbour that was a member then.
  Scheduled process faults happen at their tick: the plant asks the launcher
  to kill, restart, stop or continue the agent's process and waits for the
  answer, so the run equals the in-process run bit for bit.
* real time: the plant paces ticks by the wall clock and never waits; an
  agent answers the newest reading it has.

Threads (lock-step): commands, readings and shares are taken on Zenoh's own
network thread (direct callbacks: no hand-over to a Python thread per
message). The plant's tick loop is woken once per tick, by the command that
completes it. An agent runs its tick on the network thread that brought the
reading, unless it must wait (before START, or for late shares at a protocol
tick): then its main thread takes it, so Zenoh's thread never blocks.

``FORMATION_TRACE=FOLDER`` makes each process record per-tick timestamps
(:class:`TickTrace`); ``benchmarks/trace_ticks.py FOLDER`` shows where a
tick's time goes (docs/speed.md).
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from agents.protocol import prepare as prepare_protocol
from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import AliveWatcher, Token, declare_alive
from bus.messages import Control, ControlKind, RunBounds, SensorReading, Telemetry, encode
from bus.session import BusConfig, open_session, publisher, wait_matched
from formation.journal import Journal
from formation.loop import (
    AgentLoop,
    Membership,
    PlantLoop,
    ProcessEvent,
    schedule,
    silent_windows,
)
from formation.reports import AgentReport, PlantReport
from formation.scenario import Scenario
from formation.telemetry import Telemetrist
from formation.trace import (
    A_COMMAND_SENT,
    A_COMPUTED,
    A_READY,
    A_RECEIVED,
    A_SHARE_SENT,
    AGENT_MARKS,
    P_BUILT,
    P_SENT,
    P_START,
    P_STEPPED,
    P_WOKE,
    PLANT_MARKS,
    TickTrace,
)

log = logging.getLogger("formation.nodes")

RESEND_S = 0.25  # lock-step: send a reading again when its command is this late
# A launcher unseen this long is gone. Not at once: a process stopped (SIGSTOP) for longer
# than the link lease loses every link, sees every token vanish, and reconnects on SIGCONT.
LAUNCHER_GRACE_S = 3.0
PROGRESS_EVERY_S = 0.5  # the plant says where it is at least this often (the watchdog reads it)


@dataclass
class NodeOptions:
    run_id: str
    bus: BusConfig
    seed: int
    clock: str = "lockstep"
    record: bool = False  # publish telemetry for a recorder
    incarnation: int = 0  # agents: which life (a restarted agent's is > 0)
    joined_tick: int = 0  # agents: the tick it (re)joins at; > 0 means no START to wait for
    peers: tuple[int, ...] | None = None  # agents rejoining: the members to see before READY
    journal: Path | None = None  # agents: append every protocol sample here (survives SIGKILL)


class Node:
    """What both processes share: the session, control traffic, liveliness, the launcher."""

    def __init__(self, scenario: Scenario, opts: NodeOptions, role: str, sender: str | int):
        self.scenario = scenario
        self.opts = opts
        self.run = opts.run_id
        self.role = role
        self.sender = sender
        self.bounds = RunBounds(scenario.n_agents, scenario.ticks)
        self.session = open_session(opts.bus)
        self.control_in: Fifo[Control] = Fifo()
        self.subscriptions: list[Subscription] = []
        self.subscribe(keys.control(self.run, keys.LAUNCHER), self.control_in.sink)
        self.control_pub = publisher(self.session, keys.control(self.run, sender))
        self.telemetry_pub = None
        if opts.record:
            # Reliable for lock-step: the recording must hold every sample.
            self.telemetry_pub = publisher(
                self.session, keys.telemetry(self.run, sender), reliable=opts.clock == "lockstep"
            )
        self.on_alive: list = []  # called (on Zenoh's thread) when someone joins or leaves
        self._launcher_seen = False
        self._launcher_missing_since: float | None = None
        self.watcher = AliveWatcher(self.session, self.run, on_event=self._alive_event)
        self.token: Token | None = None  # declared by ready()

    def _alive_event(self, event) -> None:
        if event.role == keys.LAUNCHER:
            if event.joined:
                self._launcher_seen = True
                self._launcher_missing_since = None
            else:
                self._launcher_missing_since = time.monotonic()
        for f in self.on_alive:
            f(event)

    def launcher_lost(self) -> bool:
        """The launcher was seen and has been gone for ``LAUNCHER_GRACE_S``."""
        since = self._launcher_missing_since
        return (
            self._launcher_seen
            and since is not None
            and time.monotonic() - since > LAUNCHER_GRACE_S
        )

    def subscribe(self, key: str, sink, **kw) -> Subscription:
        sub = Subscription(self.session, key, sink, bounds=self.bounds, **kw)
        self.subscriptions.append(sub)
        return sub

    def receive_stats(self) -> dict[str, dict]:
        return {s.name: s.snapshot() for s in self.subscriptions}

    def publish_telemetry(self, msg: Telemetry) -> None:
        if self.telemetry_pub is not None:
            self.telemetry_pub.put(encode(msg))

    def control(self, kind: ControlKind, tick: int = 0, text: str = "") -> None:
        self.control_pub.put(encode(Control(kind, keys.control_sender_id(self.sender), tick, text)))

    def ready(self, timeout: float) -> None:
        """Declare liveliness, wait to be heard by the launcher, say READY."""
        self.token = declare_alive(self.session, self.run, self.role)
        if not wait_matched(self.control_pub, timeout):
            raise NodeError(
                f"{self.role}: nobody listens on the run's control key after {timeout:g} s"
            )
        self.control(ControlKind.READY, self.opts.incarnation)

    def wait_control(self, kind: ControlKind, timeout: float | None) -> Control | None:
        return self.control_in.wait_for(lambda c: c.kind == kind, timeout)

    def done(self, report_json: str, timeout: float) -> None:
        """Report, then stay until the launcher says "exit" (a close does not flush)."""
        self.control(ControlKind.DONE, 0, report_json)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.launcher_lost():
            if self.control_in.wait_for(lambda c: c.kind == ControlKind.STOP and c.text == "exit",
                                        0.5) is not None:  # fmt: skip
                return

    def close(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.watcher.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


class NodeError(RuntimeError):
    """A process that cannot go on; the message says why in one line."""


# -- tracing ---------------------------------------------------------------------------------
def run_plant(scenario: Scenario, opts: NodeOptions) -> int:
    """The world plant process: ticks the world, hands out readings, applies commands."""
    node = Node(scenario, opts, keys.PLANT, keys.PLANT)
    try:
        return PlantProcess(node).run()
    finally:
        node.close()


class PlantProcess:
    def __init__(self, node: Node) -> None:
        self.node = node
        sc = self.sc = node.scenario
        self.rt = sc.runtime
        self.n = sc.n_agents
        self.fault_seed = sc.fault_config.resolved(node.opts.seed)
        tel = Telemetrist("plant", node.publish_telemetry) if node.opts.record else None
        self.loop = PlantLoop(sc.world, sc.fault_config, node.opts.seed, self.fault_seed,
                              sc.formation_every, tel)  # fmt: skip
        self.membership = Membership(self.n, schedule(sc.fault_config, sc.control_period, sc.ticks))
        self.scheduled_out: set[int] = set()  # crashed or paused by the schedule
        self.unscheduled_out: set[int] = set()  # seen dead or unresponsive
        self.misses = {i: 0 for i in range(self.n)}
        self.trace = TickTrace.from_env("plant", sc.ticks, PLANT_MARKS,
                                        ("sensor_put", "command_rx"), self.n)  # fmt: skip
        # Commands are offered on Zenoh's own thread (direct): the arrival that completes
        # a tick wakes the tick loop, one thread hand-over per tick instead of one more
        # per command. The offer is short (an inbox push under a lock), never a wait.
        node.subscribe(keys.any_command(node.run), self.on_command, direct=True)
        node.on_alive.append(lambda _event: self.loop.commands.wake())
        self.sensor_pubs = [
            publisher(node.session, keys.sensor(node.run, i)) for i in range(self.n)
        ]
        self.roles = [keys.agent_role(i) for i in range(self.n)]
        self._alive_seen: frozenset[str] | None = None
        self._alive_agents: frozenset[int] = frozenset()

    def on_command(self, _sender, cmd) -> None:
        if self.trace is not None:
            self.trace.mark_first("command_rx", cmd.tick, cmd.agent_id)
        self.loop.offer_command(cmd)

    def alive_agents(self) -> frozenset[int]:
        """The agents whose liveliness the bus reports (kept until someone joins or leaves)."""
        alive = self.node.watcher.snapshot()
        if alive is not self._alive_seen:
            self._alive_agents = frozenset(i for i, r in enumerate(self.roles) if r in alive)
            self._alive_seen = alive
        return self._alive_agents

    def run(self) -> int:
        node, rt = self.node, self.rt
        node.ready(rt.startup_timeout_s)
        for pub in self.sensor_pubs:
            wait_matched(pub, rt.startup_timeout_s)
        if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
            print("plant: no START from the launcher", file=sys.stderr)
            return 3
        # The launcher saw every READY, but this session's view of who is alive may lag:
        # an agent not yet seen would count as gone from tick 0.
        node.watcher.wait_alive([keys.agent_role(i) for i in range(self.n)], rt.startup_timeout_s)
        start = time.perf_counter()
        last_progress = 0.0
        trace = self.trace
        if trace is not None:
            trace.cpu(0)
        for k in range(self.sc.ticks):
            if trace is not None:
                trace.mark(k, P_START)
            if node.launcher_lost():
                print("plant: the launcher is gone; stopping", file=sys.stderr)
                return 4
            self._membership(k)
            if node.opts.clock == "realtime":
                self._tick_realtime(k, start)
            else:
                self._tick_lockstep(k)
            self.loop.step()
            if trace is not None:
                trace.mark(k, P_STEPPED)
            now = time.perf_counter()
            if k % 200 == 0 or now - last_progress > PROGRESS_EVERY_S:
                node.control(ControlKind.PROGRESS, k)
                last_progress = now
        wall = time.perf_counter() - start
        if trace is not None:
            trace.cpu(1)
            trace.dump()
        if self.loop.tel is not None:
            self.loop.tel.flush()
        node.done(self._report(wall).to_json(), rt.startup_timeout_s)
        return 0

    # -- membership -------------------------------------------------------------
    def _membership(self, k: int) -> None:
        for ev in self.membership.due(k):
            self._scheduled(ev)
        alive = self.alive_agents()
        members = self.membership.members()
        for i in sorted(members - self.scheduled_out - alive):
            self._change(ProcessEvent(k, "gone", i, scheduled=False))
            self.unscheduled_out.add(i)

    def _change(self, ev: ProcessEvent) -> None:
        self.membership.apply(ev)
        self.loop.membership_event(ev, ev.tick * self.sc.control_period)
        log.warning("plant: tick %d: agent %d %s", ev.tick, ev.agent, ev.kind)

    def _scheduled(self, ev: ProcessEvent) -> None:
        """Carry out a scheduled process fault through the launcher, then apply it."""
        i = ev.agent
        action = {"crash": "kill", "restart": "restart", "pause": "stop", "resume": "cont"}[ev.kind]
        incarnation = self.membership.incarnation[i] + (ev.kind == "restart")
        peers = sorted(self.membership.members() - self.scheduled_out - {i})
        request = json.dumps({"action": action, "agent": i, "incarnation": incarnation,
                              "tick": ev.tick, "peers": peers})  # fmt: skip
        self.node.control(ControlKind.FAULT, ev.tick, request)
        timeout = self.rt.startup_timeout_s * 2
        ack = self.node.control_in.wait_for(
            lambda c: c.kind == ControlKind.FAULT and c.tick == ev.tick and c.text == request,
            timeout,
        )
        if ack is None:
            raise NodeError(f"plant: the launcher did not {action} agent {i} within {timeout:g} s")
        if ev.kind in ("crash", "pause"):
            self.scheduled_out.add(i)
        else:
            # A process stopped longer than the link lease lost its links: it is a member
            # again once the bus sees it again.
            if not self.node.watcher.wait_alive([keys.agent_role(i)], timeout):
                raise NodeError(f"plant: agent {i} did not come back within {timeout:g} s")
            self.scheduled_out.discard(i)
            self.unscheduled_out.discard(i)
        self._change(ev)

    # -- a tick ------------------------------------------------------------------
    def _publish(self, readings: list[SensorReading]) -> None:
        trace = self.trace
        for r in readings:
            if trace is not None:
                trace.mark_first("sensor_put", r.tick, r.agent_id)
            self.sensor_pubs[r.agent_id].put(encode(r))

    def _tick_lockstep(self, k: int) -> None:
        loop, rt = self.loop, self.rt
        roster = self.membership.roster
        members = [a for a, _ in roster]
        # Readings also go to agents seen gone that are alive again, so they catch up.
        back = sorted(self.unscheduled_out & self.alive_agents())
        readings = {r.agent_id: r for r in loop.readings(roster, members + back)}
        if self.trace is not None:
            self.trace.mark(k, P_BUILT)
        self._publish(list(readings.values()))
        if self.trace is not None:
            self.trace.mark(k, P_SENT)
        deadline = time.perf_counter() + rt.deadline_s
        want = [str(i) for i in members]

        def alive() -> set[str]:
            return {str(i) for i in self.alive_agents() | self.scheduled_out}

        while True:
            left = deadline - time.perf_counter()
            missing = loop.commands.wait_raw(want, k, max(0.0, min(left, RESEND_S)), alive)
            if not missing or left <= 0:
                break
            self._publish([readings[int(m)] for m in missing])
        if self.trace is not None:
            self.trace.mark(k, P_WOKE)
        for m in sorted(missing):
            i = int(m)
            self.misses[i] += 1
            log.warning("plant: tick %d: no command from agent %d in %g s", k, i, rt.deadline_s)
            self._change(ProcessEvent(k + 1, "gone", i, scheduled=False))
            self.unscheduled_out.add(i)
        for i in back:
            if loop.commands.raw_tick(str(i)) >= k:  # it answered this tick: a member again
                self.unscheduled_out.discard(i)
                self._change(ProcessEvent(k + 1, "back", i, scheduled=False))

    def _tick_realtime(self, k: int, start: float) -> None:
        roster = self.membership.roster
        self._publish(self.loop.readings(roster))
        due = start + (k + 1) * self.sc.control_period / self.rt.realtime_speed
        left = due - time.perf_counter()
        if left > 0:
            time.sleep(left)  # real time: the wall clock paces the ticks

    def _report(self, wall: float) -> PlantReport:
        rep = self.loop.report(self.membership.log, wall, self.misses)
        rep.receive = self.node.receive_stats()
        return rep


# -- an agent -------------------------------------------------------------------------------
def run_agent(scenario: Scenario, agent_id: int, opts: NodeOptions) -> int:
    """One robot agent process: its brain, ticked by its readings."""
    node = Node(scenario, opts, keys.agent_role(agent_id), agent_id)
    try:
        return AgentProcess(node, agent_id).run()
    finally:
        node.close()


class AgentProcess:
    def __init__(self, node: Node, agent_id: int) -> None:
        self.node = node
        sc = self.sc = node.scenario
        self.rt = sc.runtime
        self.id = agent_id
        opts = node.opts
        tel = Telemetrist(f"agent/{agent_id}", node.publish_telemetry) if opts.record else None
        events = schedule(sc.fault_config, sc.control_period, sc.ticks)
        self.loop = AgentLoop(sc.agents[agent_id], sc.fault_config,
                              sc.fault_config.resolved(opts.seed), opts.incarnation,
                              opts.joined_tick, tel,
                              silent_windows(events, sc.formation_every))  # fmt: skip
        self.lockstep = opts.clock == "lockstep"
        self.started = threading.Event()
        self.finished = threading.Event()
        # Lock-step: the network thread runs a tick itself when it need not wait, else hands
        # the reading to the main thread; the lock keeps ticks (and their bookkeeping) whole.
        self.tick_lock = threading.Lock()
        self.handover: Fifo[SensorReading] = Fifo()
        self.handed_tick = -1  # the newest tick handed to the main thread
        self.last_tick = -1
        self.last_cmd: bytes | None = None
        self.share_waits = 0
        self.share_misses = 0
        self.errors = 0
        self.sensors: Fifo[SensorReading] = Fifo()
        self.journal = Journal(opts.journal) if opts.journal else None
        self.trace = TickTrace.from_env(f"agent-{agent_id}.{opts.incarnation}", sc.ticks,
                                        AGENT_MARKS)  # fmt: skip
        # Readings and shares are taken on Zenoh's network thread (direct): see on_reading.
        node.subscribe(keys.sensor(node.run, agent_id),
                       self.on_reading if self.lockstep else self.sensors.sink,
                       direct=True)  # fmt: skip
        node.subscribe(keys.any_share(node.run), lambda _s, share: self.loop.offer_share(share),
                       direct=True)  # fmt: skip
        node.on_alive.append(lambda _event: self.loop.shares.wake())
        self.cmd_pub = publisher(node.session, keys.command(node.run, agent_id))
        self.share_pub = publisher(node.session, keys.share(node.run, agent_id))
        self.neighbour_roles = {keys.agent_role(j): str(j) for j in self.loop.hears}
        self._alive_seen: frozenset[str] | None = None
        self._alive_neighbours: set[str] = set()

    def alive_neighbours(self) -> set[str]:
        """Neighbours whose liveliness the bus reports (kept until someone joins or leaves)."""
        alive = self.node.watcher.snapshot()
        if alive is not self._alive_seen:
            self._alive_neighbours = {j for r, j in self.neighbour_roles.items() if r in alive}
            self._alive_seen = alive
        return self._alive_neighbours

    def on_reading(self, _sender, reading: SensorReading) -> None:
        """Lock-step, on Zenoh's network thread: run the tick right here when it need not
        wait (no thread hand-over at all: the common case), else hand it to the main thread.

        A tick waits before START (a reading can overtake this process's own START
        bookkeeping: never drop it) and at a protocol tick whose neighbours' shares
        have not all arrived. Zenoh's thread itself never blocks.
        """
        if self.trace is not None:
            self.trace.mark_once(reading.tick, A_RECEIVED)
        k = reading.tick
        with self.tick_lock:
            if self.finished.is_set():
                return
            if k <= self.last_tick:
                if k == self.last_tick and self.last_cmd is not None:
                    self.cmd_pub.put(self.last_cmd)  # the plant did not get it: again
                return
            if k <= self.handed_tick:
                return  # the main thread has it (this is the plant sending it again)
            if self.started.is_set():
                loop = self.loop
                sources = loop.wait_sources(reading)
                if not sources or not loop.shares.wait_raw(sources, k - loop.every, 0.0,
                                                           self.alive_neighbours):  # fmt: skip
                    self.share_waits += bool(sources)
                    self._tick(reading)
                    return
            self.handed_tick = k
        self.handover.put(reading)

    def _handed(self, reading: SensorReading) -> None:
        """Lock-step, on the main thread: wait for the shares this tick needs, then run it."""
        loop = self.loop
        sources = loop.wait_sources(reading)
        if sources:
            missing = loop.shares.wait_raw(sources, reading.tick - loop.every,
                                           self.rt.deadline_s, self.alive_neighbours)  # fmt: skip
            if missing:
                log.warning("agent %d: tick %d: no share from %s in time", self.id,
                            reading.tick, sorted(missing))  # fmt: skip
        with self.tick_lock:
            if sources:
                self.share_waits += 1
                self.share_misses += bool(missing)
            if reading.tick > self.last_tick and not self.finished.is_set():
                self._tick(reading)

    def _tick(self, reading: SensorReading) -> None:
        """One tick: the brain's step, then the command (the plant waits for it) and share."""
        try:
            self.tick_once(reading)
        except Exception:
            self.errors += 1
            log.exception("agent %d: tick %d failed", self.id, reading.tick)
            self.finished.set()
        if reading.tick >= self.sc.ticks - 1:
            self.finished.set()

    def tick_once(self, reading: SensorReading) -> None:
        loop = self.loop
        trace = self.trace
        if trace is not None:
            trace.mark(reading.tick, A_READY)
        loop.offer_reading(reading)
        cmd, share = loop.tick(reading)
        if trace is not None:
            trace.mark(reading.tick, A_COMPUTED)
        self.last_tick = reading.tick
        self.last_cmd = encode(cmd)
        self.cmd_pub.put(self.last_cmd)  # first: the plant is waiting for it
        if trace is not None:
            trace.mark(reading.tick, A_COMMAND_SENT)
        if share is not None:
            self.share_pub.put(encode(share))
            if trace is not None:
                trace.mark(reading.tick, A_SHARE_SENT)
        if self.journal is not None and reading.tick % loop.every == 0:
            self.journal.write(loop, reading.tick)  # after the sends: off the critical path

    def run(self) -> int:
        node, rt, opts = self.node, self.rt, self.node.opts
        prepare_protocol(self.sc.n_agents)  # before READY: not in the first tick
        node.ready(rt.startup_timeout_s)
        wait_matched(self.cmd_pub, rt.startup_timeout_s)
        if self.loop.hears:
            wait_matched(self.share_pub, rt.startup_timeout_s)
        if opts.joined_tick == 0:
            if node.wait_control(ControlKind.START, rt.startup_timeout_s * 3) is None:
                why = "the launcher is gone" if node.launcher_lost() else "no START"
                print(f"agent {self.id}: {why}", file=sys.stderr)
                return 3
        # Neighbours not yet seen alive would not be waited for at the first barrier (and a
        # neighbour this session has no link to yet would not get its shares).
        peers = (list(self.neighbour_roles) if opts.peers is None
                 else [keys.agent_role(j) for j in opts.peers if j in self.loop.hears])  # fmt: skip
        node.watcher.wait_alive(peers, rt.startup_timeout_s)
        if self.trace is not None:
            self.trace.cpu(0)
        self.started.set()
        stop_seen = threading.Event()

        def stopped() -> bool:
            if node.launcher_lost():
                return True
            if node.control_in.wait_for(lambda c: c.kind == ControlKind.STOP, 0) is not None:
                stop_seen.set()
            return stop_seen.is_set()

        if self.lockstep:
            # Most ticks run on the network thread; this one takes those that must wait.
            while not self.finished.is_set() and not stopped():
                reading = self.handover.get(timeout=0.2)
                if reading is not None:
                    self._handed(reading)
            self.finished.wait(rt.deadline_s)  # a STOP may overtake the last tick's bookkeeping
        else:
            while True:
                reading = self.sensors.get(timeout=0.05)
                if reading is None:
                    if stopped():
                        break
                    continue
                newer = self.sensors.drain()  # answer the newest reading; the rest are stale
                newest = newer[-1] if newer else reading
                if newest.tick > self.last_tick:
                    self.tick_once(newest)
        self.finished.set()
        if self.trace is not None:
            self.trace.cpu(1)
            self.trace.dump()
        if node.launcher_lost():
            print(f"agent {self.id}: the launcher is gone; stopping", file=sys.stderr)
            return 4
        if self.loop.tel is not None:
            self.loop.tel.flush()
        if self.lockstep and not stop_seen.is_set():
            node.wait_control(ControlKind.STOP, rt.startup_timeout_s * 3)
        node.done(self._report().to_json(), rt.startup_timeout_s)
        return 0

    def _report(self) -> AgentReport:
        rep = self.loop.report(share_waits=self.share_waits, share_misses=self.share_misses,
                               errors=self.errors)  # fmt: skip
        rep.receive = self.node.receive_stats()
        return rep
