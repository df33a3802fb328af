"""The one tick loop: what reaches each process, what it computes, what it sends.

Both runners call exactly this code, so they apply every fault in the same
place and order and a lock-step run over the bus equals the in-process run
bit for bit:

* :class:`Membership` - who has a live brain at each tick (the roster): the
  schedule of crashes and pauses, plus, in a distributed run, processes the
  plant sees die or stop answering. The plant decides it and every reading
  carries it, so the plant and every agent agree on who takes part.
* :class:`PlantLoop` - commands in (through the command channel's faults),
  the world's step, readings out; the robots' firmware holds a robot whose
  commands stop.
* :class:`AgentLoop` - a reading in (through the sensor channel's faults),
  shares in (through the share channel's faults and the communication
  range), the brain's step, a command and a share out.

A tick k, at t_k = k Ts: the plant hands out the readings of its state at
t_k; each member agent answers with its command for tick k (and, on protocol
ticks, a share); the plant applies the newest command delivered by t_k and
steps the world to t_{k+1}. The runners only move messages between these
objects (a function call in process, Zenoh in a distributed run).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields

from agents.agent import RobotAgent
from agents.config import AgentConfig
from agents.relay import beyond
from agents.safety import RELAXED_MODES
from bus.delivery import Inbox
from bus.faults import PLANT, FaultConfig, FaultInjector, LinkStats, first_tick, link_name
from bus.messages import NeighbourShare, SensorReading, WheelCommand
from formation import telemetry as tm
from formation.history import AgentSample, PlantSample
from formation.reports import AgentReport, PlantReport
from plant.interface import Observation, WorldConfig
from plant.world import World

Roster = tuple[tuple[int, int], ...]  # (agent, tick it joined), sorted by agent


# -- membership -----------------------------------------------------------------------------
@dataclass(frozen=True)
class ProcessEvent:
    """A change of membership at ``tick``: crash, restart, pause, resume, gone, back."""

    tick: int
    kind: str
    agent: int
    scheduled: bool = True


def schedule(faults: FaultConfig, period: float, ticks: int) -> list[ProcessEvent]:
    """The scheduled process faults as membership events, in tick order."""
    events = []
    for c in faults.crashes:
        k = first_tick(c.at_s, period)
        events.append(ProcessEvent(k, "crash", c.agent))
        if c.down_s is not None:
            events.append(ProcessEvent(max(k + 1, first_tick(c.at_s + c.down_s, period)), "restart",
                                       c.agent))  # fmt: skip
    for p in faults.pauses:
        k = first_tick(p.at_s, period)
        events.append(ProcessEvent(k, "pause", p.agent))
        events.append(
            ProcessEvent(max(k + 1, first_tick(p.at_s + p.pause_s, period)), "resume", p.agent)
        )
    return sorted((e for e in events if e.tick < ticks), key=lambda e: (e.tick, e.agent, e.kind))


class Membership:
    """Who has a live brain, tick by tick."""

    JOINS = ("restart", "resume", "back")
    LEAVES = ("crash", "pause", "gone")

    def __init__(self, n: int, events: Iterable[ProcessEvent] = ()) -> None:
        self.n = n
        self.joined: dict[int, int] = {i: 0 for i in range(n)}
        self.incarnation = [0] * n
        self.pending = sorted(events, key=lambda e: (e.tick, e.agent, e.kind))
        self.log: list[ProcessEvent] = []
        self._roster: Roster = tuple(sorted(self.joined.items()))

    def due(self, tick: int) -> list[ProcessEvent]:
        """The scheduled events of ``tick`` (removed from the schedule, not yet applied)."""
        out = []
        while self.pending and self.pending[0].tick <= tick:
            out.append(self.pending.pop(0))
        return out

    def apply(self, ev: ProcessEvent) -> None:
        if ev.kind in self.LEAVES:
            self.joined.pop(ev.agent, None)
        elif ev.kind in self.JOINS:
            self.joined[ev.agent] = ev.tick
            if ev.kind == "restart":
                self.incarnation[ev.agent] += 1
        else:
            raise ValueError(f"unknown membership event {ev.kind!r}")
        self.log.append(ev)
        self._roster = tuple(sorted(self.joined.items()))

    @property
    def roster(self) -> Roster:
        return self._roster

    def members(self) -> frozenset[int]:
        return frozenset(self.joined)


NEVER = 2**62  # the end of a window that does not end (a crash without a restart)


def silent_windows(events: Iterable[ProcessEvent], every: int) -> dict[int, list[tuple[int, int]]]:
    """Per agent, the share ticks [start, end) around its scheduled crashes and pauses.

    A share of such a tick is dropped by every receiver, in both runners: shares sent
    while an agent is frozen, and its last protocol tick's share before it is stopped
    or killed (a process stopped right after its command may not have flushed that
    share, and one stopped longer than the link lease loses what was in flight to it).
    Without this, what arrives across a pause or crash depends on timing, and a
    distributed run would not reproduce the in-process run bit for bit.
    """
    out: dict[int, list[tuple[int, int]]] = {}
    start: dict[int, int] = {}
    for ev in events:
        if ev.kind in ("pause", "crash"):
            start[ev.agent] = ev.tick - every
        elif ev.kind in ("resume", "restart") and ev.agent in start:
            out.setdefault(ev.agent, []).append((start.pop(ev.agent), ev.tick))
    for agent, a in start.items():  # never back
        out.setdefault(agent, []).append((a, NEVER))
    return out


def _in_windows(k: int, windows: list[tuple[int, int]]) -> bool:
    return any(a <= k < b for a, b in windows)


def members_at(roster: Roster, tick: int) -> set[int]:
    """Members of ``roster`` that were already members at ``tick``."""
    return {a for a, joined in roster if joined <= tick}


def awaited(alive: set[str], roster: Roster, seen: dict[str, int]) -> set[str]:
    """Who a lock-step wait for shares holds on to: the senders the bus reports alive, and
    the members of ``roster`` not yet seen alive in their present life (joined tick).

    A restarted agent is a member again as soon as the plant sees it, but its liveliness may
    reach another agent later (on a loaded machine: traced, a survivor ticked without the
    restarted agent's first share, which the in-process run always has, and the runs
    differed). Only a sender seen alive in its present life and gone since is not waited for
    (a death the roster does not know yet). ``seen`` maps a sender to the joined tick of the
    life it was last seen alive in, and is updated here."""
    joined = _note_seen(alive, roster, seen)
    return alive | {j for j, t in joined.items() if seen.get(j) != t}


def unseen(alive: set[str], roster: Roster, seen: dict[str, int], among: set[str]) -> set[str]:
    """The members of ``roster`` in ``among`` not yet seen alive in their present life: who
    a share sent now could miss. A process declares its subscribers before its liveliness
    token, and a link carries declarations in order, so once a member's token has reached
    this process, this process's publications reach that member. A restarted (or resumed)
    agent is a member from its joined tick, but until its token arrives here a share can be
    routed past it, which the in-process run never does. Updates ``seen`` as
    :func:`awaited` does."""
    joined = _note_seen(alive, roster, seen)
    return {j for j in among if j in joined and seen.get(j) != joined[j]}


def _note_seen(alive: set[str], roster: Roster, seen: dict[str, int]) -> dict[str, int]:
    """``roster`` as {sender: joined tick}, after noting in ``seen`` the life of every
    member reported alive."""
    joined = {str(a): t for a, t in roster}
    for j in alive:
        if j in joined:
            seen[j] = joined[j]
    return joined


# -- the plant ----------------------------------------------------------------------------
class PlantLoop:
    """The plant's side of every tick: commands in, the world's step, readings out."""

    def __init__(self, config: WorldConfig, faults: FaultConfig, seed: int, fault_seed: int,
                 every: int, tel: tm.Telemetrist | None = None) -> None:  # fmt: skip
        self.world = World(config)
        self.obs: Observation = self.world.reset(seed)
        self.n = config.n_robots
        self.period = config.control_period
        self.every = every
        self.faults = faults
        self.injector = FaultInjector(faults, fault_seed)
        self.commands: Inbox[WheelCommand] = Inbox(self.injector, PLANT, self.period)
        # Per robot the wheel torques (C_L, C_R) it holds: a list of pairs, read by the world's
        # float step as they are (an (n, 2) array costs a conversion each way per tick).
        self.torques: list[tuple[float, float]] = [(0.0, 0.0)] * self.n
        self.newest = [-1] * self.n  # newest command tick applied, per robot
        self.samples: list[PlantSample] = []
        # Every tick: the largest tilt and the wheel torques' sum of squares (per robot).
        self.tilt_max = [0.0] * self.n
        self.torque_sq = [0.0] * self.n
        self.tel = tel
        self._detections = tm.DetectionOnsets(config.detect_every) if tel is not None else None
        self._n_events = 0
        self._roster_ids: tuple[Roster | None, list[int]] = (None, [])
        # Which robots' commands arrived for the next step (take_command fills it at once).
        self._fresh = [False] * self.n

    def readings(self, roster: Roster, to: Iterable[int] | None = None) -> list[SensorReading]:
        """The readings of the current state for robots ``to`` (default: the roster)."""
        obs = self.obs
        if to is not None:
            agents = to
        elif roster is self._roster_ids[0]:  # the same roster tuple, tick after tick
            agents = self._roster_ids[1]
        else:
            agents = [a for a, _ in roster]
            self._roster_ids = (roster, agents)
        states = obs.rows if obs.rows is not None else obs.states.tolist()
        fallen = obs.fallen.tolist()
        det, walls, applied = obs.detections, obs.walls, self.world.applied
        out = []
        tick, t, new = obs.tick, obs.t, tuple.__new__  # new: a NamedTuple without its __new__
        for i in agents:
            rows = tuple(map(tuple, det[i].tolist())) if len(det[i]) else ()
            seen = tuple(map(tuple, walls[i].tolist())) if walls and len(walls[i]) else ()
            out.append(new(SensorReading, (tick, t, i, fallen[i], tuple(states[i]), rows, roster,
                                           seen, applied[i])))  # fmt: skip
        return out

    def offer_command(self, cmd: WheelCommand) -> None:
        """A command as it arrives (any thread)."""
        self.commands.offer(str(cmd.agent_id), cmd.tick, cmd.t, cmd)

    def take_command(self, cmd: WheelCommand) -> None:
        """:meth:`offer_command` in the thread that steps (the in-process runner): a command
        the inbox would release at this step (a perfect link, nothing else waiting) is applied
        at once, as :meth:`step` applies it (a robot's commands are applied in their order
        whatever other robots' do)."""
        i, k = cmd.agent_id, cmd.tick
        if not self.commands.deliver_now(str(i), k, cmd.t, self.obs.t):
            self.commands.offer_local(str(i), k, cmd.t, cmd)
        elif k > self.newest[i]:  # step's loop, for this command
            self.newest[i] = k
            if not cmd.hold:
                a, b = cmd.torques
                self.torques[i] = (float(a), float(b))
                self._fresh[i] = True

    def step(self) -> Observation:
        """Apply the commands delivered by now, and step the world one control period."""
        obs = self.obs
        fresh = self._fresh
        newest, torques = self.newest, self.torques
        for _, cmd in self.commands.release(obs.t):
            i = cmd.agent_id
            if cmd.tick > newest[i]:
                newest[i] = cmd.tick
                if not cmd.hold:
                    a, b = cmd.torques
                    torques[i] = (float(a), float(b))  # what the (n, 2) array stored
                    fresh[i] = True
        if obs.tick % self.every == 0:
            s = obs.states
            self.samples.append(PlantSample(obs.tick, obs.t, s[:, :2].copy(), s[:, 6].copy(),
                                            s[:, 3].copy()))  # fmt: skip
        if self.tel is not None:
            self._telemetry(obs)
        self.obs = self.world.step(torques, fresh)
        self._fresh = [False] * self.n
        # Per robot on Python floats: numpy calls on 3-row arrays cost more than they do.
        tilt_max, torque_sq = self.tilt_max, self.torque_sq
        rows = self.obs.rows if self.obs.rows is not None else self.obs.states.tolist()
        for i, (state, (a, b)) in enumerate(zip(rows, torques)):
            theta = abs(state[3])
            if theta > tilt_max[i]:
                tilt_max[i] = theta
            torque_sq[i] += a * a + b * b
        if self.tel is not None and len(self.world.stats.events) > self._n_events:
            ev = self.world.stats.events
            tm.plant_events(self.tel, ev[self._n_events :])
            self._n_events = len(ev)
        return self.obs

    def _telemetry(self, obs: Observation) -> None:
        assert self.tel is not None and self._detections is not None  # with telemetry only
        tel = self.tel
        tm.plant_tick(tel, obs, self.torques, self.world.stats, *self.world.last_minima)
        new, dist = self._detections.update(obs)
        if new:
            tm.detection_events(tel, obs.tick, obs.t, new, dist)
        tm.partition_events(tel, self.faults.partitions, obs.t - self.period, obs.t, obs.tick)
        if obs.tick % self.every == 0:
            tm.link_stats(tel, self.injector, obs.tick, obs.t)
            tm.fault_events(tel, obs.tick, obs.t, self.commands.take_faults())

    def close_telemetry(self) -> None:
        """At the end of the run: the command faults since the last protocol tick, then
        everything out (as :meth:`AgentLoop.close_telemetry`)."""
        if self.tel is None:
            return
        tm.fault_events(self.tel, self.obs.tick, self.obs.t, self.commands.take_faults())
        self.tel.flush()

    def membership_event(self, ev: ProcessEvent, t: float) -> None:
        if self.tel is not None:
            tm.process_event(self.tel, ev.tick, t, ev.kind, ev.agent, ev.scheduled)

    def report(self, membership: list[ProcessEvent], wall: float,
               deadline_misses: dict[int, int] | None = None) -> PlantReport:  # fmt: skip
        """The plant's typed report of the run so far."""
        return PlantReport(
            ticks=self.obs.tick,
            sim_time=self.obs.t,
            wall_time=wall,
            final_states=self.obs.states.copy(),
            stats=self.world.stats,
            samples=self.samples,
            links=self.injector.links_dict(),
            delays=link_delays(self.injector),
            deadline_misses=deadline_misses or {},
            membership=[
                {
                    "tick": e.tick,
                    "t": e.tick * self.period,
                    "kind": e.kind,
                    "agent": e.agent,
                    "scheduled": e.scheduled,
                }
                for e in membership
            ],  # fmt: skip
            firmware_takeovers=self.world.firmware.takeovers,
            fault_seed=self.injector.seed,
            motion={
                "tilt_max_rad": [float(v) for v in self.tilt_max],
                "torque_rms_nm": [math.sqrt(v / max(2 * self.obs.tick, 1)) for v in self.torque_sq],
            },
            telemetry_sent=self.tel.sent() if self.tel is not None else {},
        )


def link_delays(injector: FaultInjector) -> dict[str, list[float]]:
    """Every delivery's delay per link ``"src->dst"`` of an injector."""
    return {link_name(lk): list(st.delays) for lk, st in sorted(injector.all_stats().items())}


# -- an agent -----------------------------------------------------------------------------
@dataclass
class AgentCounters:
    ticks: int = 0
    stale_readings: int = 0  # ticks run without a reading of that tick (predicted)
    no_reading: int = 0  # ticks with no reading at all yet (held command)
    shares_discarded: int = 0  # from robots that were not members, or from before it joined
    out_of_range: int = 0  # shares from beyond the communication range
    extra: dict = field(default_factory=dict)


class AgentLoop:
    """One agent's side of every tick: its inboxes, its brain, what it sends."""

    def __init__(self, cfg: AgentConfig, faults: FaultConfig, fault_seed: int,
                 incarnation: int = 0, joined_tick: int = 0,
                 tel: tm.Telemetrist | None = None,
                 silent: dict[int, list[tuple[int, int]]] | None = None,
                 local: bool = False) -> None:  # fmt: skip
        self.cfg = cfg
        self.id = cfg.agent_id
        self.period = cfg.control_period
        self.every = cfg.formation_every
        me = str(self.id)
        self.injector = FaultInjector(faults, fault_seed)
        self.injector.restart(me, incarnation)
        self.sensor: Inbox[SensorReading] = Inbox(self.injector, me, self.period)
        self.shares: Inbox[NeighbourShare] = Inbox(self.injector, me, self.period, self.period)
        self.agent = RobotAgent(cfg)
        self.hears = frozenset(cfg.neighbours)
        self.incarnation = incarnation
        self.joined_tick = joined_tick
        # Shares sent around a scheduled crash or pause (its own or the sender's) are
        # dropped on arrival: see silent_windows.
        self.silent = silent or {}
        self.own_silent = self.silent.get(self.id, [])
        self.reading: SensorReading | None = None  # the newest delivered
        self.samples: list[AgentSample] = []
        self.counters = AgentCounters()
        self.range = cfg.protocol.graph_radius if cfg.graph == "distance" else math.inf
        self.tel = tel
        self._switches = 0
        self._roster: Roster | None = None
        self._members: frozenset[int] = frozenset()
        self._range_stats: dict[int, LinkStats] = {}  # per sender: shares beyond the range
        # ``local``: nothing but the caller's thread offers to its inboxes (in process).
        self.local = local
        # The senders' names on the links, made once (a share is offered n - 1 times a tick).
        self._names = [str(j) for j in range(cfg.n_agents)]

    def offer_reading(self, reading: SensorReading) -> None:
        """A reading as it arrives (any thread)."""
        self.sensor.offer(PLANT, reading.tick, reading.t, reading)

    def offer_share(self, share: NeighbourShare) -> None:
        """A share as it arrives (any thread); robots it does not hear are ignored.

        Shares from before this incarnation joined, or of a tick around a scheduled
        crash or pause (:func:`silent_windows`), are dropped before the faults are
        drawn, so that both runners (which may or may not see them arrive) draw the
        same random streams.
        """
        if share.agent_id not in self.hears:
            return
        k = share.tick
        silent = self.silent  # empty unless crashes or pauses are scheduled
        if k < self.joined_tick or (
            silent
            and (_in_windows(k, self.own_silent) or _in_windows(k, silent.get(share.agent_id, [])))
        ):
            self.counters.shares_discarded += 1
            return
        j = share.agent_id
        src = self._names[j] if 0 <= j < len(self._names) else str(j)
        # Called directly, not as a bound method kept in an attribute: compiled, a direct
        # call of a compiled method costs no argument parsing (2.5 k shares a tick at n = 50).
        if self.local:
            self.shares.offer_local(src, k, share.t, share)
        else:
            self.shares.offer(src, k, share.t, share)

    def tick(self, raw: SensorReading) -> tuple[WheelCommand, NeighbourShare | None]:
        """The command (and share) for the tick of ``raw``, the plant's reading of it.

        ``raw`` carries the tick, its time and the roster; what the brain senses is
        the newest reading the sensor channel has delivered by then.
        """
        return self._tick(raw, self.sensor.release(raw.t))

    def offer_and_tick(self, reading: SensorReading) -> tuple[WheelCommand, NeighbourShare | None]:
        """:meth:`offer_reading` then :meth:`tick` on it (the in-process runner's hand-over)."""
        released = self.sensor.offer_release(PLANT, reading.tick, reading.t, reading, reading.t)
        return self._tick(reading, released)

    def _tick(
        self, raw: SensorReading, readings: list[tuple[str, SensorReading]]
    ) -> tuple[WheelCommand, NeighbourShare | None]:
        k, t = raw.tick, raw.t
        c = self.counters
        for _, r in readings:
            if self.reading is None or r.tick > self.reading.tick:
                self.reading = r
        if raw.roster is not self._roster:  # a new roster (the plant hands out the same one)
            self._roster = raw.roster
            self._members = frozenset(a for a, _ in raw.roster)
        members = self._members
        released = self.shares.release(t)
        if released:
            self._deliver(released, members)
        if self.reading is None:
            c.no_reading += 1
        elif self.reading.tick != k:
            c.stale_readings += 1
        cmd, share = self.agent.step(k, t, self.reading, members)
        c.ticks += 1
        if k % self.every == 0:
            tt = self.agent.telemetry
            fallen = self.reading is not None and self.reading.fallen
            mode = tt.safety
            relaxed = 0 if fallen or mode not in RELAXED_MODES else RELAXED_MODES.index(mode) + 1
            safe = self.agent.safe
            boxed, giving_way = not fallen and safe.boxed, not fallen and safe.giving_way
            self.samples.append(AgentSample(k, t, tt.offset, self.agent.formation, tt.team, fallen,
                                            relaxed, boxed, giving_way, self.agent.schedule.behind))  # fmt: skip
            if self.tel is not None:
                self._telemetry(k, t)
        return cmd, share

    def _deliver(self, released: list[tuple[str, NeighbourShare]], members: frozenset[int]) -> None:
        """The shares released at this tick, in their order: to the brain, unless from a
        non-member or (a "distance" graph) from beyond the range of the newest reading."""
        c = self.counters
        rng, reading = self.range, self.reading
        ranged = rng < math.inf and reading is not None
        x = y = 0.0
        if reading is not None:
            x, y = reading.state[0], reading.state[1]
        agent = self.agent
        for _, share in released:
            if share.agent_id not in members:
                c.shares_discarded += 1
                continue
            if ranged and beyond(share.position[0] - x, share.position[1] - y, rng):
                c.out_of_range += 1
                j = share.agent_id
                st = self._range_stats.get(j)
                if st is None:  # the link's counters, looked up once (this is per share)
                    st = self._range_stats[j] = self.injector.stats(j, self.id)
                st.out_of_range += 1
                continue
            agent.receive(share)

    def _telemetry(self, k: int, t: float) -> None:
        tel, a = self.tel, self.agent
        assert tel is not None  # called with telemetry only
        tm.agent_protocol(tel, a, k, t)
        self._switches = tm.agent_switches(tel, a, self._switches)
        tm.link_stats(tel, self.injector, k, t)
        tm.fault_events(tel, k, t, self.sensor.take_faults() + self.shares.take_faults())

    def close_telemetry(self) -> None:
        """At the end of the run: the faults injected since the last protocol tick (logged
        there; a share lost on the last ticks was counted, not logged), then everything out."""
        if self.tel is None:
            return
        faults = self.sensor.take_faults() + self.shares.take_faults()
        if faults:  # logged at the tick the last of them was sent
            t = max(t_send for *_, t_send in faults)
            tm.fault_events(self.tel, round(t / self.period), t, faults)
        self.tel.flush()

    def counter_values(self, **more_counters: int) -> dict[str, int]:
        """This incarnation's counters (the loop's, the agent's, and ``more_counters`` of the
        process around it): what its report and its journal hold."""
        values = ((f.name, getattr(self.counters, f.name)) for f in fields(self.counters))
        counters = {k: v for k, v in values if isinstance(v, int)}
        counters.update(
            predicted_ticks=self.agent.predicted_ticks,
            blind_ticks=self.agent.predictor.blind_ticks,  # held: its newest reading too old
            overridden_commands=self.agent.overridden,
            **more_counters,
        )
        return counters

    def report(self, **more_counters: int) -> AgentReport:
        """This incarnation's typed report of the run so far."""
        counters = self.counter_values(**more_counters)
        return AgentReport(
            agent=self.id,
            incarnation=self.incarnation,
            joined_tick=self.joined_tick,
            samples=self.samples,
            switches=[(s.t, s.from_formation, s.to_formation) for s in self.agent.switches],
            links=self.injector.links_dict(),
            delays=link_delays(self.injector),
            counters=counters,
            telemetry_sent=self.tel.sent() if self.tel is not None else {},
        )

    def wait_sources(self, raw: SensorReading) -> set[str]:
        """Neighbours whose share of the previous protocol tick this tick must hear (lock-step).

        Only on protocol ticks, only members that were members then, and nothing
        from before this agent joined (it would discard it).
        """
        k = raw.tick
        if k % self.every or k < self.every or k - self.every < self.joined_tick:
            return set()
        q = k - self.every
        if _in_windows(q, self.own_silent):
            return set()  # sent while it was frozen: dropped anyway
        then = members_at(raw.roster, q)
        silent = self.silent
        return {str(j) for j in self.hears
                if j in then and j != self.id and not _in_windows(q, silent.get(j, []))}  # fmt: skip
