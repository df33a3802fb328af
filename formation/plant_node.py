"""The world plant process of a distributed run (see :mod:`formation.nodes` for the clocks)."""

from __future__ import annotations

import json
import logging
import sys
import time

from bus import keys
from bus.messages import ControlKind, SensorReading, encode
from bus.session import publisher, wait_matched
from formation import compiled
from formation.loop import (
    Membership,
    PlantLoop,
    ProcessEvent,
    schedule,
)
from formation.nodes import (
    SLICE_S,
    Node,
    NodeError,
    NodeOptions,
)
from formation.reports import PlantReport
from formation.scenario import Scenario
from formation.telemetry import Telemetrist
from formation.trace import (
    P_BUILT,
    P_SENT,
    P_START,
    P_STEPPED,
    P_WOKE,
    PLANT_MARKS,
    TickTrace,
)

log = logging.getLogger("formation.plant_node")

RESEND_S = 0.25  # lock-step: send a reading again when its command is this late
PROGRESS_EVERY_S = 0.5  # the plant says where it is at least this often (the watchdog reads it)


def run_plant(scenario: Scenario, opts: NodeOptions) -> int:
    """The world plant process: ticks the world, hands out readings, applies commands."""
    node = Node(scenario, opts, keys.PLANT, keys.PLANT)
    restore = node.catch_sigint()
    try:
        return PlantProcess(node).run()
    finally:
        node.close()
        restore()


class PlantProcess:
    """The plant's side of a distributed run: the world's tick loop over the bus."""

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
        self._alive_or_out_key: tuple[frozenset[int], frozenset[int]] | None = None
        self._alive_or_out_names: set[str] = set()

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

    def _alive_or_out(self) -> set[str]:
        """The agents a tick's wait holds on to: alive, or out by a scheduled fault (a set
        made again only when either changed: the wait asks at every wake-up). Shared: the
        caller must not change it (wait_raw only intersects it)."""
        key = (self.alive_agents(), frozenset(self.scheduled_out))
        if key != self._alive_or_out_key:
            self._alive_or_out_key = key
            self._alive_or_out_names = {str(i) for i in key[0] | key[1]}
        return self._alive_or_out_names

    def run(self) -> int:
        """READY, START, every tick (membership, readings out, commands in, the world's
        step), then DONE with the plant's report; the process's exit status. The launcher's
        STOP "interrupted" or a SIGINT ends the ticks where they are, and the report is of
        the ticks run (the launcher's partial summary)."""
        node, rt = self.node, self.rt
        node.ready(rt.startup_timeout_s)
        for pub in self.sensor_pubs:
            wait_matched(pub, rt.startup_timeout_s)
        why = node.wait_start(rt.startup_timeout_s * 3)
        if why is not None:
            print(f"plant: {why}", file=sys.stderr)
            return 130 if node.interrupted else 3
        # The launcher saw every READY, but this session's view of who is alive may lag:
        # an agent not yet seen would count as gone from tick 0.
        node.watcher.wait_alive([keys.agent_role(i) for i in range(self.n)], rt.startup_timeout_s)
        start = time.perf_counter()
        trace = self.trace
        if trace is not None:
            trace.cpu(0)
        self._ticks(start)
        wall = time.perf_counter() - start
        if trace is not None:
            trace.cpu(1)
            trace.dump()
        if node.launcher_lost():
            print("plant: the launcher is gone; stopping", file=sys.stderr)
            return 4
        why = node.refusal()
        if why is not None:
            print(f"plant: the launcher stopped the run: {why}", file=sys.stderr)
            return 3
        self.loop.close_telemetry()
        ticks = self.loop.obs.tick
        # Interrupted, the report is of the ticks run: the launcher's partial summary (a
        # second Ctrl-C ends this process at once).
        node.done(self._report(wall).to_json(), rt.startup_timeout_s)
        if ticks < self.sc.ticks:
            print(f"plant: interrupted at tick {ticks} (t = {ticks * self.sc.control_period:.2f} s);"
                  " reported the ticks run", file=sys.stderr)  # fmt: skip
            return 130 if node.interrupted else 0
        return 0

    def _ticks(self, start: float) -> None:
        """Every tick, until the last or until the run stops (a STOP, a SIGINT, the launcher
        gone): a tick stopped while it waited for its commands is not stepped."""
        node, trace = self.node, self.trace
        last_progress = 0.0
        for k in range(self.sc.ticks):
            if trace is not None:
                trace.mark(k, P_START)
            if node.launcher_lost() or node.stopping.is_set() or not self._membership(k):
                return
            if node.opts.clock == "realtime":
                self._tick_realtime(k, start)
            elif not self._tick_lockstep(k):
                return
            self.loop.step()
            if trace is not None:
                trace.mark(k, P_STEPPED)
            now = time.perf_counter()
            if k % 200 == 0 or now - last_progress > PROGRESS_EVERY_S:
                node.control(ControlKind.PROGRESS, k)
                last_progress = now

    # -- membership -------------------------------------------------------------
    def _membership(self, k: int) -> bool:
        """The roster of tick ``k``; False if the run stopped during a scheduled fault."""
        for ev in self.membership.due(k):
            if not self._scheduled(ev):
                return False
        alive = self.alive_agents()
        members = self.membership.members()
        for i in sorted(members - self.scheduled_out - alive):
            self._change(ProcessEvent(k, "gone", i, scheduled=False))
            self.unscheduled_out.add(i)
        return True

    def _change(self, ev: ProcessEvent) -> None:
        self.membership.apply(ev)
        self.loop.membership_event(ev, ev.tick * self.sc.control_period)
        log.warning("plant: tick %d: agent %d %s", ev.tick, ev.agent, ev.kind)

    def _scheduled(self, ev: ProcessEvent) -> bool:
        """Carry out a scheduled process fault through the launcher, then apply it; False if
        the run stopped meanwhile. A launcher gone while it is asked (it crashed, say) ends
        this process, as anywhere else."""
        i = ev.agent
        action = {"crash": "kill", "restart": "restart", "pause": "stop", "resume": "cont"}[ev.kind]
        incarnation = self.membership.incarnation[i] + (ev.kind == "restart")
        peers = sorted(self.membership.members() - self.scheduled_out - {i})
        request = json.dumps({"action": action, "agent": i, "incarnation": incarnation,
                              "tick": ev.tick, "peers": peers})  # fmt: skip
        self.node.control(ControlKind.FAULT, ev.tick, request)
        timeout = self.rt.startup_timeout_s * 2
        node = self.node
        ack = node.wait_launcher(
            lambda c: c.kind == ControlKind.FAULT and c.tick == ev.tick and c.text == request,
            timeout,
        )
        if ack is None:
            if node.launcher_lost():
                raise NodeError(f"plant: the launcher is gone (asked to {action} agent {i}); "
                                "stopping")  # fmt: skip
            if node.stopping.is_set():
                return False
            raise NodeError(f"plant: the launcher did not {action} agent {i} within {timeout:g} s")
        if ev.kind in ("crash", "pause"):
            self.scheduled_out.add(i)
        else:
            # A process stopped longer than the link lease lost its links: it is a member
            # again once the bus sees it again.
            deadline = time.monotonic() + timeout
            while not node.watcher.wait_alive([keys.agent_role(i)], SLICE_S):
                if node.stopping.is_set() or node.launcher_lost():
                    return False
                if time.monotonic() > deadline:
                    raise NodeError(f"plant: agent {i} did not come back within {timeout:g} s")
            self.scheduled_out.discard(i)
            self.unscheduled_out.discard(i)
        self._change(ev)
        return True

    # -- a tick ------------------------------------------------------------------
    def _publish(self, readings: list[SensorReading]) -> None:
        trace = self.trace
        for r in readings:
            if trace is not None:
                trace.mark_first("sensor_put", r.tick, r.agent_id)
            self.sensor_pubs[r.agent_id].put(encode(r))

    def _tick_lockstep(self, k: int) -> bool:
        """Tick ``k``'s readings out and its commands in; False if the run stopped first."""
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
        while True:
            left = deadline - time.perf_counter()
            missing = loop.commands.wait_raw(want, k, max(0.0, min(left, RESEND_S)),
                                             self._alive_or_out)  # fmt: skip
            if not missing or left <= 0:
                break
            if self.node.stopping.is_set():
                return False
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
        return True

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
        rep.code = compiled.status()
        return rep
