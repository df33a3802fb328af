"""One robot's brain: formation protocol, formation switching, target estimate, motion control.

A :class:`RobotAgent` sees only its own :class:`SensorReading` (the newest one
that reached it, possibly late) and the :class:`NeighbourShare` messages that
reach it. It keeps the latest share of each neighbour with its age and never
waits for one, so a silent neighbour cannot stall it. The same class runs in
the in-process run and in its own process.

Two rates: every control tick the motion path (reference filter + motion
controller, pure Python floats: it is the hot loop) turns the planar command
into wheel torques; every ``formation_every`` ticks the protocol (eq. 4-9)
updates the planar command from what the robot knows of the team, and the
safety layer (agents/safe_motion.py: navigation, then the CBF filter) makes it
safe and free of deadlocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from agents.config import AgentConfig
from agents.estimate import SENT_KEPT, StatePredictor
from agents.formations import world_points
from agents.motion import make_controller
from agents.pace import Schedule, along_path_lag
from agents.passage import TrailFollower, predecessor
from agents.protocol import (
    ENUMERATE_IN_PYTHON_UP_TO,
    assign,
    assignment_cost,
    avoidance_term,
    centred_points,
    consensus_term,
    heading_reference,
    lead_time,
    position_windows,
    prepare,
    reference_window,
    target_consensus,
    tracking_term,
)
from agents.relay import RelayTable, TeamRecords
from agents.safe_motion import BRAKE_SPEED, _interval, clip_along, keeps_heading
from agents.safe_motion import make as make_safe_motion
from bus.messages import (
    DET_KIND,
    Detected,
    NeighbourShare,
    SensorReading,
    WheelCommand,
)
from model.robot import P_DOT, PSI, PSI_DOT, THETA, THETA_DOT, P

if TYPE_CHECKING:
    import numpy as np

# Detections that are obstacles for switching and avoidance (eq. 7-8 with the detection radius).
OBSTACLE_KINDS = (Detected.OBSTACLE, Detected.FALLEN_ROBOT, Detected.INERT_ROBOT, Detected.WALL)


@dataclass
class Switch:
    t: float
    from_formation: int
    to_formation: int


@dataclass
class AgentTelemetry:
    """What the agent computed at its last protocol update (for dashboards)."""

    u1: tuple[float, float] = (0.0, 0.0)
    u2: tuple[float, float] = (0.0, 0.0)
    u3: tuple[float, float] = (0.0, 0.0)
    V: tuple[float, float] = (0.0, 0.0)
    slot: tuple[float, float] = (math.nan, math.nan)
    target: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    point: int = -1
    offset: tuple[float, float] = (math.nan, math.nan)  # its point relative to the target
    error: float = math.nan
    detecting: bool = False
    team: int = 0  # robots in the formation it computes
    V_nom: tuple[float, float] = (0.0, 0.0)  # eq. 9's command, before the safety layer
    navigation: str = "off"  # the navigator's mode: direct, detour, reform (off: none)
    safety: str = "off"  # the filter's mode: nominal, filtered, robot_slack, least_violation


def wheel_torques(v: tuple[float, float]) -> tuple[float, float]:
    """[C_L, C_R] of v = (C_L + C_R, C_L - C_R): the command as sent, and what a reading's
    applied torques are compared with."""
    return (0.5 * (v[0] + v[1]), 0.5 * (v[0] - v[1]))


class RobotAgent:
    """A robot's brain; :meth:`step` once per control tick."""

    def __init__(self, config: AgentConfig):
        self.cfg = config
        self.id = config.agent_id
        self.neighbours = list(config.neighbours)
        self._neighbours = frozenset(config.neighbours)
        self._points: dict[tuple[int, int], tuple[float, list[tuple[float, float]]]] = {}
        pp, Ts = config.protocol, config.control_period
        self._heading_decay = math.exp(-Ts / pp.heading_tau)
        self._speed_gain = 1.0 - math.exp(-Ts / pp.speed_tau)
        self.predictor = StatePredictor(config.motion.A, config.motion.B, Ts, config.blind_hold)
        prepare(config.n_agents)  # a formation's points: one per robot
        self.reset()

    def reset(self) -> None:
        cfg = self.cfg
        self.controller = make_controller(cfg.motion)
        self.latest: dict[int, NeighbourShare] = {}
        # Rows RELAY_COLUMNS relayed by neighbours: what a robot knows of robots it does
        # not hear itself (graphs that are not complete).
        self.relayed = RelayTable(self.id, cfg.n_agents)
        self.formation = cfg.reference_formation
        self.last_detection_t = -math.inf
        self.switches: list[Switch] = []
        self.assignment: dict[int, int] = {}
        self._assignment_formation = -1
        # The formation points of the last map (a list _formation_points made and keeps,
        # never changed) and protocol.centred_points of them.
        self._centred: tuple[list, tuple[np.ndarray, np.ndarray]] | None = None
        self.X_ref = [0.0] * 6
        self.psi_ref = 0.0
        self._turn = "asked"  # SafeMotion.choose_turn's choice at the last protocol tick
        self._turn_way, self._turn_to = 1.0, 0.0
        self.V = (0.0, 0.0)
        self.v = (0.0, 0.0)  # the last command [C_L + C_R, C_L - C_R]
        self.overridden = 0  # commands the plant reported it applied otherwise
        self.target = cfg.target.at(0.0) if cfg.informed else None
        self.target_t = 0.0
        period = cfg.control_period * cfg.formation_every
        self.schedule = Schedule(cfg.pace, period, cfg.protocol.v_max)  # its delay D (pace.py)
        self.telemetry = AgentTelemetry()
        self.safe = make_safe_motion(self.id, cfg.robot_radius, cfg.protocol, period)
        pp = cfg.protocol  # _advance_reference's position_window answers, its rate limit
        self._windows = position_windows(pp)
        self._a_max = pp.accel_max * cfg.control_period
        self._lead_s = lead_time(cfg.motion.K) if pp.reference_pull == "filter" else 0.0
        self._last_walls: tuple = ()
        self._in_open = False  # see _plan and _advance_reference (p_window_reform)
        self.passage = (TrailFollower(cfg.protocol.passage_params)
                        if cfg.protocol.passage == "trail" else None)  # fmt: skip
        self._heading = cfg.target.heading  # the formation's heading (uninformed, turning path)
        self._path_heading, self._view_whole = self._heading, True  # see _plan
        self.started = False
        self.predictor.reset()
        self._last_detections: tuple = ()
        self._scan: SensorReading | None = None  # the newest scan not used yet
        self._scan_tick = -1  # the tick of the newest scan

    # -- messages -----------------------------------------------------------------
    def receive(self, share: NeighbourShare) -> None:
        """Keep the newest share of each neighbour (older, reordered ones are ignored)."""
        j = share.agent_id
        if j == self.id or j not in self._neighbours or share.blind:
            return
        old = self.latest.get(j)
        if old is None or share.tick > old.tick:
            self.latest[j] = share
        self.relayed.merge(share.known)

    def forget(self, j: int) -> None:
        """Drop what is known of robot ``j`` (it left the team)."""
        self.latest.pop(j, None)
        self.relayed.forget(j)

    def known(self) -> TeamRecords:
        """The freshest record known of every other robot: its own share if that is
        newest, else what a neighbour relayed (agents/relay.py)."""
        return self.relayed.view(self.latest)

    def records(self) -> dict[int, tuple[float, tuple[float, float], tuple[float, float], bool]]:
        """{id: (t, position, velocity, fallen)} of :meth:`known`."""
        return self.known().records()

    @property
    def predicted_ticks(self) -> int:
        """Ticks run on a predicted state (no fresh reading)."""
        return self.predictor.predicted_ticks

    # -- one control tick -----------------------------------------------------------
    def step(
        self, tick: int, t: float, reading: SensorReading | None, members: frozenset[int]
    ) -> tuple[WheelCommand, NeighbourShare | None]:
        """The command for ``tick`` (and the share, on protocol ticks).

        ``reading`` is the newest reading that has reached the robot; when it is
        older than ``tick`` (lost or late on the sensor channel) the robot runs on a prediction
        from it with its nominal model and the commands it sent, or holds (``blind_hold``).
        ``members`` are the robots with a live brain at this tick (the roster).
        """
        state = self.predictor.at(tick, reading, self.v)  # the reading, or predicted from it
        cfg = self.cfg
        protocol_tick = tick % cfg.formation_every == 0
        if state is None:  # nothing sensed (yet, or lately): the firmware holds it, nothing to tell
            share, self.started, self.v = None, False, (0.0, 0.0)  # start again from a reading
            if protocol_tick:
                share = NeighbourShare(tick, t, self.id, (0.0, 0.0), (0.0, 0.0), False,
                                       self.formation, False, informed=cfg.informed,
                                       blind=True)  # fmt: skip
            return WheelCommand(tick, t, self.id, (0.0, 0.0), hold=True), share
        assert reading is not None  # a state estimate exists only from a reading
        fallen = bool(reading.fallen)
        X = state[2:]
        if not self.started:
            self.controller.reset(X)
            self.psi_ref = X[PSI]
            self.X_ref = [X[P], 0.0, 0.0, 0.0, X[PSI], 0.0]
            self.started = True
        share = None
        if reading.tick > self._scan_tick and reading.tick % cfg.formation_every == 0:
            # A range-sensor scan (the plant scans on protocol ticks), this tick's or a late
            # one: kept for the next protocol tick. Taking only this tick's left a robot
            # whose readings are all late (a sensor delay) blind to every obstacle.
            self._scan, self._scan_tick = reading, reading.tick
        if protocol_tick:
            scan = self._scan
            detections = None
            if scan is not None:  # not used yet: its detections, else the last ones (None)
                detections, self._last_walls, self._scan = scan.detections, scan.walls, None
            share = self._protocol(tick, t, state, detections, fallen, members)
        if fallen:
            v = (0.0, 0.0)
        else:
            self._learn_applied(tick, reading)
            self._advance_reference(X)
            v = self.controller.step(X, self.X_ref)
        self.v = v
        self.predictor.command(tick, v)
        # WheelCommand without its __new__:
        return tuple.__new__(WheelCommand, (tick, t, self.id, wheel_torques(v), False)), share

    def _learn_applied(self, tick: int, reading: SensorReading) -> None:
        """A fresh reading reports the torques the robot applied over the last period; when
        they are not the command the controller sent then (lost or late, so the plant held
        an older one, or overridden by the firmware's hold), the controller learns the
        torques that drove the robot and how long ago it sent them (MotionController.correct):
        L1 and the disturbance observer decide by that lag whether their model-based
        estimates (L1's predictor, eq. 11; the observer) run again on them."""
        sent = self.predictor.sent  # its commands by tick: none for a tick it did not run
        if reading.tick != tick or tick - 1 not in sent:
            return
        # Which of its own commands the plant held (the last that reached it), if any: how
        # late the torques that drove the robot were sent (0: as sent, nothing to learn).
        applied, lag_s = reading.applied, math.inf
        for k in range(tick - 1, tick - 1 - SENT_KEPT, -1):
            v = sent.get(k)
            if v is not None and wheel_torques(v) == applied:
                lag_s = (tick - 1 - k) * self.cfg.control_period
                break
        if lag_s == 0.0:
            return
        a, b = applied
        self.controller.correct((a + b, a - b), lag_s)
        self.overridden += 1

    # -- the formation protocol (eq. 4-9) --------------------------------------------
    def _team_view(
        self, t: float, position: tuple[float, float], known: TeamRecords, members: frozenset[int]
    ) -> tuple[list[int], list[tuple[float, float]], list[float]]:
        """Ids and positions of the robots this agent knows of, itself first.

        Every member robot known, directly or relayed by a neighbour (so that on
        a ring or a line every agent maps the whole team, and all reach the same
        map); a position is extrapolated by its velocity over its age; robots not
        heard of for ``stale_after``, fallen, or not members (no live brain) are
        left out. The graph still decides who pulls whom in u1 (eq. 5): relayed
        robots enter with a_ij = 0, and on a "distance" graph so do robots beyond
        its range (the time-varying graph of section 3.1).
        """
        pp = self.cfg.protocol
        rng2 = pp.graph_radius**2 if self.cfg.graph == "distance" else math.inf
        return known.team(self.id, t, position, members, pp.stale_after, rng2,
                          self.cfg.adjacency_row)  # fmt: skip

    def _formation_points(self, n_active: int, heading: float) -> list[tuple[float, float]]:
        """The formation's points for ``n_active`` robots, turned to ``heading`` (cached for
        the last heading: it changes only where the target's path turns)."""
        key = (self.formation, n_active)
        cached = self._points.get(key)
        if cached is None or cached[0] != heading:
            f = self.cfg.formations[self.formation]
            pts = world_points(f.points(n_active), heading)
            cached = self._points[key] = (heading, [(float(x), float(y)) for x, y in pts])
        return cached[1]

    def _frame(self, t: float, target: tuple[float, float, float, float]) -> tuple[float, float]:
        """(heading, turn rate) of the formation: the path's, known to an informed robot; an
        uninformed one on a turning path takes its estimate's direction of motion."""
        path = self.cfg.target
        if not path.turns:
            return path.heading, 0.0
        if self.cfg.informed:
            heading, rate = path.frame(self.schedule.time(t))
            return heading, rate * self.schedule.rate
        if math.hypot(target[2], target[3]) > 0.05:
            self._heading = math.atan2(target[3], target[2])
        return self._heading, 0.0

    def _update_assignment(self, ids: list[int], P: list, points: list) -> None:
        """Theorem 3.1's map, kept unless a new one lowers L^F by ``assign_margin``."""
        if len(points) > ENUMERATE_IN_PYTHON_UP_TO:  # its centred columns, kept with them
            if self._centred is None or self._centred[0] is not points:
                self._centred = (points, centred_points(points))
            best = assign(P, points, self._centred[1])
        else:
            best = assign(P, points)
        known = [self.assignment.get(j, -1) for j in ids]
        keep = (
            self._assignment_formation == self.formation
            and (not known or min(known) >= 0)  # ints: all(k >= 0), all(k < len) by min, max
            and len(set(known)) == len(known)
            and (not known or max(known) < len(points))
        )
        if keep and known != best and self._in_file():
            best = known  # ordered passage: the file's order holds while it passes
        if keep and known != best:
            c_old = assignment_cost(P, points, known)
            c_new = assignment_cost(P, points, best)
            if c_new >= (1.0 - self.cfg.protocol.assign_margin) * c_old:
                best = known
        assignment: dict[int, int] = {}  # dict(zip(ids, best)), typed (compiled: in C)
        for j, k in zip(ids, best):
            assignment[j] = k
        self.assignment = assignment
        self._assignment_formation = self.formation

    def _switch_formation(self, t: float, detections) -> None:
        """To ``cfg.avoid_formation`` on any detection, back after ``switch_hold`` s."""
        cfg = self.cfg
        if detections is not None:
            detecting = any(row[DET_KIND] in OBSTACLE_KINDS for row in detections)
            self.telemetry.detecting = detecting
            if detecting:
                self.last_detection_t = t
        for s in self.latest.values():
            if s.detecting and t - s.t <= cfg.protocol.stale_after:
                self.last_detection_t = max(self.last_detection_t, s.t)
        recent = t - self.last_detection_t < cfg.switch_hold
        want = cfg.avoid_formation if recent else cfg.reference_formation
        if want != self.formation:
            self.switches.append(Switch(t, self.formation, want))
            self.formation = want
            if want == cfg.reference_formation and self.safe.navigator is not None:
                self.safe.navigator.reform_from(t)  # past the obstacles: re-form without delay

    def _estimate_target(self, t: float) -> tuple[float, float, float, float]:
        """An uninformed robot's virtual navigator: it tracks the leader by consensus with
        its fresh neighbours (protocol.target_consensus). Before it has heard anyone it holds
        where it is.
        """
        cfg = self.cfg
        pp = cfg.protocol
        fresh = [s for s in self.latest.values() if t - s.t <= pp.stale_after]
        if self.target is None:
            # Before it has heard anyone its best guess is where it stands, at rest.
            here = self.predictor.state
            assert here is not None  # the protocol runs on a state estimate
            self.target = (float(here[0]), float(here[1]), 0.0, 0.0)
            self.target_t = t
        self.target = target_consensus(t, self.target, self.target_t, fresh, pp.target_gain)
        self.target_t = t
        return self.target

    def _protocol(
        self,
        tick: int,
        t: float,
        state: list[float],
        detections,
        fallen: bool,
        members: frozenset[int],
    ) -> NeighbourShare:
        cfg = self.cfg
        self._switch_formation(t, detections)
        self.schedule.merge(t, [s.behind for s in self.latest.values()])
        on_path = cfg.target.at(self.schedule.time(t))  # the path's own state at t - D
        # The virtual navigator: known (c(t - D) of eq. 6, at the team's pace), or estimated.
        target = self.schedule.paced(on_path) if cfg.informed else self._estimate_target(t)
        position = (state[0], state[1])
        heading = state[2 + PSI]
        speed = state[2 + P_DOT]
        velocity = (speed * math.cos(heading), speed * math.sin(heading))
        self.telemetry.target = target
        known = self.known()
        self._plan(t, position, detections, members, target, known, velocity, heading)
        path_speed = math.hypot(on_path[2], on_path[3])  # the path's own, not the paced one
        lag = along_path_lag(position, self.telemetry.slot, self._path_heading)
        self.schedule.lagged(lag, path_speed > 0.0 and self._view_whole and not fallen, path_speed)
        return NeighbourShare(
            tick, t, self.id, position, velocity, self.telemetry.detecting, self.formation,
            fallen, target, cfg.informed, known.known(), False, self.safe.share(),
            self.safe.boxed, self.schedule.behind,
        )  # fmt: skip

    def _plan(
        self,
        t: float,
        position: tuple[float, float],
        detections,
        members: frozenset[int],
        target: tuple[float, float, float, float],
        known: TeamRecords,
        velocity: tuple[float, float] = (0.0, 0.0),
        heading_now: float | None = None,
    ) -> None:
        """The planar command V of eq. 9 from the team view, the map and the target, then
        made safe (agents/safe_motion.py)."""
        pp = self.cfg.protocol
        ids, P_team, a_row = self._team_view(t, position, known, members)
        n_fallen = known.n_fallen(members)
        n_members = len(members) + (self.id not in members)  # len(members | {self.id})
        heading, turn_rate = self._frame(t, target)
        self._path_heading, self._view_whole = heading, len(ids) >= n_members - n_fallen
        points = self._formation_points(max(n_members - n_fallen, len(ids)), heading)
        self._update_assignment(ids, P_team, points)
        d = [points[self.assignment[j]] for j in ids]
        dx, dy = d[0]
        slot = (target[0] + dx, target[1] + dy)
        # The slot's velocity: the target's, and the formation's turn about it (omega x d).
        slot_v = (target[2] - turn_rate * dy, target[3] + turn_rate * dx)
        trail = self._trail(t, position, known, ids, P_team)
        u3 = self._avoidance(position, detections)
        k = pp.k_u
        if trail is None:
            P_tilde = [(p[0] - q[0], p[1] - q[1]) for p, q in zip(P_team, d)]
            # Divided by the degree so that the loop gain does not grow with the team.
            degree = max(sum(a_row), 1.0)
            u1x, u1y = consensus_term(0, P_tilde, a_row, pp.eps)
            u1 = (u1x / degree, u1y / degree)
            u2 = tracking_term(position, slot, pp.eps)
            Vx = k * (u1[0] + u2[0] + pp.k_avoid * u3[0])
            Vy = k * (u1[1] + u2[1] + pp.k_avoid * u3[1])
            if pp.feedforward:
                Vx += slot_v[0]
                Vy += slot_v[1]
        else:  # ordered passage: u2 tracks the trail point at the trail's speed
            # No u1, u3: the trail replaces the offsets, and u3 held followers in front of the
            # trail's gap (docs/safety.md, round 5); the filter keeps the barriers.
            u1 = (0.0, 0.0)
            u2 = tracking_term(position, trail.aim, pp.eps)
            Vx, Vy = trail.speed * u2[0], trail.speed * u2[1]
        speed = math.hypot(Vx, Vy)
        if speed > pp.v_max:
            Vx, Vy = Vx * (pp.v_max / speed), Vy * (pp.v_max / speed)
        tel = self.telemetry
        tel.V_nom = (Vx, Vy)
        safe = self.safe
        if safe.filter is not None or safe.navigator is not None:  # safe.on
            robots = self._heard(t, known, members)
            detections_fresh = detections is not None
            detections = self._last_detections  # this scan's, or the last one's (see _avoidance)
            Vx, Vy = safe.plan(t, position, velocity, (Vx, Vy), slot, slot_v, detections,
                               self._last_walls, robots, self._detours(t),
                               detections_fresh, heading_now, trail is not None)  # fmt: skip
            tel.navigation = safe.nav_result.mode if safe.nav_result is not None else "off"
            if safe.filter is not None and heading_now is not None:
                ref = self.X_ref
                c, s = math.cos(heading_now), math.sin(heading_now)
                p_dot = velocity[0] * c + velocity[1] * s
                # The end the control ticks will turn to: held while it brakes first.
                psi_to = (self.psi_ref if safe.hold_heading(p_dot, Vx * c + Vy * s, c, s)
                          else heading_reference(Vx, Vy, ref[PSI], self.psi_ref, 1e-3))  # fmt: skip
                self._turn = safe.choose_turn(position, heading_now, p_dot, (Vx, Vy), ref[PSI],
                                              psi_to)  # fmt: skip
                self._turn_way = -1.0 if psi_to > ref[PSI] else 1.0  # the long way's sense
                self._turn_to = psi_to
            tel.safety = safe.result.mode if safe.result is not None else "off"
        self.V = (Vx, Vy)
        # In the open until the next protocol tick (_advance_reference's p_window_reform):
        # back in the reference formation, nothing detected, the filter's command nominal.
        self._in_open = (
            self.formation == self.cfg.reference_formation
            and (safe.result is None or safe.result.mode == "nominal")
            and not any(row[DET_KIND] in OBSTACLE_KINDS for row in self._last_detections)
        )
        tel.u1, tel.u2, tel.u3, tel.V, tel.slot = u1, u2, u3, self.V, slot
        tel.point = self.assignment[self.id]
        tel.offset = (dx, dy)
        tel.error = math.hypot(position[0] - slot[0], position[1] - slot[1])
        tel.team = len(ids)

    def _in_file(self) -> bool:
        """Ordered passage is on and the team is in its avoidance formation, a line."""
        cfg = self.cfg
        return (self.passage is not None and self.formation == cfg.avoid_formation
                and self.formation != cfg.reference_formation
                and cfg.formations[self.formation].shape == "line")  # fmt: skip

    def _trail(self, t: float, position, known: TeamRecords, ids: list[int], P_team: list):
        """The reference on the predecessor's trail (agents/passage.py), or None (track the
        slot): only with ``passage = "trail"``, while the team is in its avoidance formation
        (obstacles near: a detection within ``switch_hold``) and that is a line, for a robot
        that is not at its head and hears its predecessor."""
        follower = self.passage
        if follower is None:
            return None
        records = known.records()
        follower.hear(t, records)
        if not self._in_file():
            follower.following = None
            return None
        j = predecessor(self.assignment, self.id)
        if j is None or j not in ids:  # the head, or its predecessor is not heard: the slot
            follower.following = None
            return None
        spacing = self.cfg.formations[self.formation].spacing
        return follower.reference(position, j, P_team[ids.index(j)], records[j][2], spacing)

    def _heard(self, t: float, known: TeamRecords, members: frozenset[int]) -> list:
        """The robots of the safety filter (TeamRecords.heard)."""
        return known.heard(t, members, self.cfg.protocol.stale_after)

    def _detours(self, t: float) -> list[tuple[int, int, int]]:
        """The fresh neighbours' detours (NeighbourShare.detour)."""
        stale = self.cfg.protocol.stale_after
        return [s.detour for s in self.latest.values() if s.detour[2] and t - s.t <= stale]

    def _avoidance(self, P_i: tuple[float, float], detections) -> tuple[float, float]:
        """u3 (eq. 8) over sensed obstacles, robots without a brain and the other robots."""
        if detections is None:
            detections = self._last_detections
        else:
            self._last_detections = detections
        if not detections:
            return (0.0, 0.0)
        cfg, pp = self.cfg, self.cfg.protocol
        R = [pp.agent_avoid_radius if row[DET_KIND] == Detected.ROBOT else cfg.detection_radius
             for row in detections]  # fmt: skip
        return avoidance_term(
            P_i, [(row[2], row[3]) for row in detections], cfg.robot_radius,
            [row[4] for row in detections], R, pp.avoid_limit,
        )  # fmt: skip

    # -- from the planar command to the motion references -------------------------------
    def _advance_reference(self, X: list[float]) -> None:
        """X_ref = [p_ref, 0, v_ref, 0, psi_ref, psi_dot_ref] from the planar command V.

        psi_ref is V's direction, v_ref its component along the current heading
        (negative: backing away while facing the wrong way), p_ref integrates v_ref and stays
        within ``p_window`` of p so a blocked robot does not wind up.
        """
        Ts, psi, ref, safe = self.cfg.control_period, X[PSI], self.X_ref, self.safe
        vx, vy = self.V
        c, s = math.cos(psi), math.sin(psi)
        v_along = vx * c + vy * s  # signed, along the heading
        rows = safe.rows  # none without a filter
        if not rows:
            # Nothing in reach (or no filter): hold_heading says no, clip_speed keeps v.
            self.psi_ref = psi_ref = heading_reference(vx, vy, ref[PSI], self.psi_ref, 1e-3)
            v_cmd, lo, hi = v_along, 0.0, 0.0  # (lo, hi: unused); free: v_cmd == v_along
            free = self._in_open and (safe.filter is None or v_along == v_along)
        else:
            # hold_heading's and clip_speed's first interval (the same one), computed once
            lo, hi = _interval(rows, c, s)
            if not keeps_heading(X[P_DOT], v_along, lo, hi):  # pushed back, or braking first
                self.psi_ref = heading_reference(vx, vy, ref[PSI], self.psi_ref, 1e-3)
            psi_ref = self.psi_ref  # the speeds safe along psi and the headings it turns through:
            v_cmd = clip_along(rows, v_along, psi, psi_ref, lo, hi, safe.n_hard)
            # In the open (p_window_reform below), and the speed clip did not change it.
            free = self._in_open and v_cmd == v_along
        target, turn = psi_ref, self._turn
        if turn != "asked":
            # The plan holds for the end it was made for (not for one hold_heading keeps).
            planned = abs(math.remainder(target - self._turn_to, 2 * math.pi)) < 1e-9
            if planned and turn == "other" and (target - ref[PSI]) * self._turn_way < 0:
                target += self._turn_way * 2 * math.pi  # the long way round
            elif planned and turn == "brake" and abs(X[P_DOT]) > BRAKE_SPEED:
                target = ref[PSI]  # straight on until it has braked
                v_cmd = clip_along(rows, 0.0, psi, psi, lo, hi, safe.n_hard) if rows else 0.0
                free = False
        # First-order reference filter: psi_ref and its rate. The rate feeds the
        # K[1, 5] psi_dot_ref term, whose zero cancels the slow yaw pole (-0.31).
        psi_f = target + (ref[PSI] - target) * self._heading_decay
        ref[PSI_DOT] = (psi_f - ref[PSI]) / Ts
        ref[PSI] = psi_f
        # Filtered too: a balancing robot first rolls back to accelerate
        # (non-minimum phase), by more the harder it is asked to.
        v_ref = ref[P_DOT]
        dv = (v_cmd - v_ref) * self._speed_gain
        a_max = self._a_max
        dv = -a_max if -a_max > dv else dv  # min(max(dv, -a_max), a_max): the same choices
        dv = a_max if a_max < dv else dv  # (ties and NaN) as comparisons
        ref[P_DOT] = v_ref = v_ref + dv
        p = X[P]
        # position_window(pp, free, target - psi), near barriers no lead the filter forbids
        back, ahead = reference_window(self._windows, target - psi, free, bool(rows), lo, hi,
                                       v_ref, self._lead_s)  # fmt: skip
        p_ref, lo_p, hi_p = ref[P] + v_ref * Ts, p - back, p + ahead
        p_ref = lo_p if lo_p > p_ref else p_ref  # min(max(p_ref, lo_p), hi_p) as comparisons
        ref[P] = hi_p if hi_p < p_ref else p_ref
        ref[THETA] = ref[THETA_DOT] = 0.0
