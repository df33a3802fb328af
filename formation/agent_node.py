"""One robot agent process of a distributed run (see :mod:`formation.nodes` for the clocks)."""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import Callable

from bus import keys
from bus.endpoint import Fifo
from bus.messages import SensorReading, encode
from bus.session import publisher, wait_matched
from formation import compiled
from formation.journal import Journal
from formation.loop import (
    AgentLoop,
    awaited,
    schedule,
    silent_windows,
    unseen,
)
from formation.nodes import (
    Node,
    NodeOptions,
)
from formation.reports import AgentReport
from formation.scenario import Scenario
from formation.telemetry import Telemetrist
from formation.trace import (
    A_COMMAND_SENT,
    A_COMPUTED,
    A_READY,
    A_RECEIVED,
    A_SHARE_SENT,
    AGENT_MARKS,
    TickTrace,
)

log = logging.getLogger("formation.agent_node")


# -- an agent -------------------------------------------------------------------------------
def run_agent(scenario: Scenario, agent_id: int, opts: NodeOptions) -> int:
    """One robot agent process: its brain, ticked by its readings."""
    node = Node(scenario, opts, keys.agent_role(agent_id), agent_id)
    restore = node.catch_sigint()
    try:
        return AgentProcess(node, agent_id).run()
    finally:
        node.close()
        restore()


class AgentProcess:
    """One agent's side of a distributed run: its brain, ticked by the readings it gets."""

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
        self.last_of_run = sc.ticks - 1  # (a property: computed once, not every tick)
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
        self._seen_life: dict[str, int] = {}  # formation.loop.awaited and unseen
        self._hearers = set(self.neighbour_roles.values())  # who this agent's shares go to
        self._roster_seen: tuple = ()  # the last roster whose hearers were all seen alive

    def alive_neighbours(self) -> set[str]:
        """Neighbours whose liveliness the bus reports (kept until someone joins or leaves)."""
        alive = self.node.watcher.snapshot()
        if alive is not self._alive_seen:
            self._alive_neighbours = {j for r, j in self.neighbour_roles.items() if r in alive}
            self._alive_seen = alive
        return self._alive_neighbours

    def unseen_hearers(self, reading: SensorReading) -> set[str]:
        """Neighbours in this tick's roster not yet seen alive in their present life, at a
        tick whose share goes out (formation.loop.unseen): a share published before a
        restarted neighbour's token arrived here can miss it. Checked once per roster."""
        if reading.tick % self.loop.every or reading.roster == self._roster_seen:
            return set()
        left = unseen(self.alive_neighbours(), reading.roster, self._seen_life,
                      self._hearers)  # fmt: skip
        if not left:
            self._roster_seen = reading.roster
        return left

    def awaited_for(self, reading: SensorReading) -> Callable[[], set[str]]:
        """Who a wait for this tick's shares holds on to (formation.loop.awaited)."""
        return lambda: awaited(self.alive_neighbours(), reading.roster, self._seen_life)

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
            if self.started.is_set() and not self.unseen_hearers(reading):
                loop = self.loop
                sources = loop.wait_sources(reading)
                if not sources or not loop.shares.wait_raw(sources, k - loop.every, 0.0,
                                                           self.awaited_for(reading)):  # fmt: skip
                    self.share_waits += bool(sources)
                    self._tick(reading)
                    return
            self.handed_tick = k
        self.handover.put(reading)

    def _handed(self, reading: SensorReading) -> None:
        """Lock-step, on the main thread: wait until the neighbours this tick's share goes to
        are seen alive and for the shares this tick needs, then run it."""
        loop = self.loop
        left = self.unseen_hearers(reading)
        if left and not self.node.watcher.wait_alive({keys.agent_role(int(j)) for j in left},
                                                     self.rt.deadline_s):  # fmt: skip
            log.warning("agent %d: tick %d: %s not seen alive in time; its share may miss "
                        "them", self.id, reading.tick, sorted(left))  # fmt: skip
        sources = loop.wait_sources(reading)
        if sources:
            missing = loop.shares.wait_raw(sources, reading.tick - loop.every,
                                           self.rt.deadline_s, self.awaited_for(reading))  # fmt: skip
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
        if reading.tick >= self.last_of_run:
            self.finished.set()

    def tick_once(self, reading: SensorReading) -> None:
        """The brain's tick for ``reading``, then its command (first) and share out."""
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
            self.journal.write(loop, reading.tick, loop.counter_values(**self._more_counters()))

    def run(self) -> int:
        """READY, START, ticks until the run ends (lock-step or real time), then DONE with
        this incarnation's report; the process's exit status."""
        node, rt = self.node, self.rt
        why = self._start()
        if why is not None:
            print(f"agent {self.id}: {why}", file=sys.stderr)
            return 130 if node.interrupted else 3
        if self.trace is not None:
            self.trace.cpu(0)
        self.started.set()

        def stopped() -> bool:
            return node.stopping.is_set() or node.launcher_lost()

        if self.lockstep:
            self._run_lockstep(stopped)
        else:
            self._run_realtime(stopped)
        self.finished.set()
        if self.trace is not None:
            self.trace.cpu(1)
            self.trace.dump()
        if node.launcher_lost():
            print(f"agent {self.id}: the launcher is gone; stopping", file=sys.stderr)
            return 4
        if self.lockstep and not node.stopping.is_set():
            node.wait_stop(rt.startup_timeout_s * 3)  # the last tick is in: the plant's "finish"
        if node.launcher_lost():
            print(f"agent {self.id}: the launcher is gone; stopping", file=sys.stderr)
            return 4
        refused = node.refusal()
        if refused is not None:
            print(f"agent {self.id}: the launcher stopped the run: {refused}", file=sys.stderr)
            return 3
        self.loop.close_telemetry()
        node.done(self._report().to_json(), rt.startup_timeout_s)
        if node.interrupting:
            print(f"agent {self.id}: interrupted after tick {self.last_tick}; reported",
                  file=sys.stderr)  # fmt: skip
            return 130 if node.interrupted else 0
        return 0

    def _start(self) -> str | None:
        """READY, the links, START and the neighbours seen alive; why not, if it cannot start."""
        node, rt, opts = self.node, self.rt, self.node.opts
        node.ready(rt.startup_timeout_s)
        wait_matched(self.cmd_pub, rt.startup_timeout_s)
        if self.loop.hears:
            wait_matched(self.share_pub, rt.startup_timeout_s)
        if opts.joined_tick == 0:
            why = node.wait_start(rt.startup_timeout_s * 3)
            if why is not None:
                return why
        # Neighbours not yet seen alive would not be waited for at the first barrier (and a
        # neighbour this session has no link to yet would not get its shares).
        peers = (list(self.neighbour_roles) if opts.peers is None
                 else [keys.agent_role(j) for j in opts.peers if j in self.loop.hears])  # fmt: skip
        node.watcher.wait_alive(peers, rt.startup_timeout_s)
        return None

    def _run_lockstep(self, stopped: Callable[[], bool]) -> None:
        # Most ticks run on the network thread; this one takes those that must wait.
        while not self.finished.is_set() and not stopped():
            reading = self.handover.get(timeout=0.2)
            if reading is not None:
                self._handed(reading)
        if not self.node.interrupting:  # "finish" may overtake the last tick's bookkeeping
            self.finished.wait(self.rt.deadline_s)

    def _run_realtime(self, stopped: Callable[[], bool]) -> None:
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

    def _more_counters(self) -> dict[str, int]:
        """The process's own counters, besides the loop's (in its report and its journal)."""
        return {"share_waits": self.share_waits, "share_misses": self.share_misses,
                "errors": self.errors}  # fmt: skip

    def _report(self) -> AgentReport:
        rep = self.loop.report(**self._more_counters())
        rep.receive = self.node.receive_stats()
        rep.code = compiled.status()
        return rep
