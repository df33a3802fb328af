"""One robot's brain: formation protocol + formation switching + motion control.

A :class:`RobotAgent` sees only its own :class:`SensorReading` and the
:class:`NeighbourShare` messages that reach it. It keeps the latest share of
each neighbour with its age and never waits for one, so a silent neighbour
cannot stall it. The same class runs in-process and as its own process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.formations import Formation, world_points
from agents.graph import distance_limited
from agents.l1 import L1Params
from agents.motion import PIDGains, make_controller
from agents.protocol import (
    assign,
    assignment_cost,
    avoidance_term,
    consensus_term,
    heading_reference,
    tracking_term,
)
from bus.messages import NeighbourShare, SensorReading, WheelCommand
from model.robot import torques_from_v

OBSTACLE, ROBOT, FALLEN_ROBOT = 0, 1, 2


@dataclass(frozen=True)
class ProtocolParams:
    """Gains of the planar law V = v_target + k_u (u1 + u2 + u3) (eq. 9)."""

    k_u: float = 0.25  # m/s per unit of u
    eps: float = 1.0  # boundary layer of the normalised terms (eq. 5-6), m
    k_avoid: float = 1.0  # weight of u3
    avoid_limit: float = 4.0  # cap of |u3| per object
    agent_avoid_radius: float = 1.5  # R for other robots in eq. 7-8, m
    v_max: float = 2.0  # saturation of the planar speed command, m/s
    feedforward: bool = True  # add the navigator's velocity to V
    assign_margin: float = 0.2  # re-map only if L^F drops by this fraction
    stale_after: float = 1.0  # s: a neighbour silent this long is left out
    p_window: float = 1.0  # m: |p_ref - p| is held within this (anti-windup)
    heading_tau: float = 0.3  # s: time constant of the heading reference filter
    speed_tau: float = 0.2  # s: time constant of the speed reference filter
    accel_max: float = 1.0  # m/s^2: rate limit of the speed reference
    graph_radius: float = np.inf  # for "distance" graphs


@dataclass(frozen=True)
class AgentConfig:
    agent_id: int
    n_agents: int
    adjacency_row: np.ndarray  # (n,)
    graph: str
    formations: tuple[Formation, ...]
    reference_formation: int
    avoid_formation: int
    switch_hold: float  # s without detection before going back (section 4: 3 s)
    target_start: np.ndarray  # (2,)
    target_velocity: np.ndarray  # (2,)
    robot_radius: float
    detection_radius: float
    controller: str
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    control_period: float
    formation_every: int  # control ticks per protocol update
    l1: L1Params = L1Params()
    pid: PIDGains = PIDGains((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    protocol: ProtocolParams = ProtocolParams()


@dataclass
class Switch:
    t: float
    from_formation: int
    to_formation: int


@dataclass
class AgentTelemetry:
    """What the agent computed at its last protocol update (for dashboards)."""

    u1: np.ndarray = field(default_factory=lambda: np.zeros(2))
    u2: np.ndarray = field(default_factory=lambda: np.zeros(2))
    u3: np.ndarray = field(default_factory=lambda: np.zeros(2))
    V: np.ndarray = field(default_factory=lambda: np.zeros(2))
    slot: np.ndarray = field(default_factory=lambda: np.zeros(2))
    point: int = -1
    error: float = 0.0
    detecting: bool = False


class RobotAgent:
    def __init__(self, config: AgentConfig):
        self.cfg = config
        self.id = config.agent_id
        self.controller = make_controller(
            config.controller,
            config.A,
            config.B,
            config.K,
            config.control_period,
            config.l1,
            config.pid,
        )
        self.neighbours = [j for j in range(config.n_agents) if config.adjacency_row[j] > 0]
        self._points = {}
        pp, Ts = config.protocol, config.control_period
        self._heading_decay = math.exp(-Ts / pp.heading_tau)
        self._speed_gain = 1.0 - math.exp(-Ts / pp.speed_tau)
        self.reset()

    def reset(self) -> None:
        cfg = self.cfg
        self.latest: dict[int, NeighbourShare] = {}
        # Rows [id, t, x, y, vx, vy, fallen] relayed by neighbours: what a robot knows of
        # robots it does not hear itself (graphs that are not complete).
        self.relayed: dict[int, np.ndarray] = {}
        self.formation = cfg.reference_formation
        self.last_detection_t = -np.inf
        self.switches: list[Switch] = []
        self.assignment: dict[int, int] = {}
        self._assignment_formation = -1
        self.X_ref = None
        self.psi_ref = 0.0
        self.V = np.zeros(2)
        self.telemetry = AgentTelemetry()
        self.started = False

    # -- messages -----------------------------------------------------------------
    def receive(self, share: NeighbourShare) -> None:
        """Keep the newest share of each neighbour (older, reordered ones are ignored)."""
        j = share.agent_id
        if j == self.id or j not in self.neighbours:
            return
        old = self.latest.get(j)
        if old is None or share.tick > old.tick:
            self.latest[j] = share
        for row in share.known:
            k = int(row[0])
            if k != self.id and (k not in self.relayed or row[1] > self.relayed[k][1]):
                self.relayed[k] = row.copy()

    def records(self) -> dict[int, tuple[float, np.ndarray, np.ndarray, bool]]:
        """The freshest (t, position, velocity, fallen) known of every other robot:
        its own share if that is newest, else what a neighbour relayed."""
        out = {k: (float(r[1]), r[2:4], r[4:6], bool(r[6])) for k, r in self.relayed.items()}
        for j, s in self.latest.items():
            if j not in out or s.t >= out[j][0]:
                out[j] = (s.t, s.position, s.velocity, s.fallen)
        return out

    def neighbour_ages(self, t: float) -> dict[int, float]:
        return {j: t - s.t for j, s in self.latest.items()}

    # -- one control tick -----------------------------------------------------------
    def step(self, reading: SensorReading) -> tuple[WheelCommand, NeighbourShare | None]:
        cfg = self.cfg
        X = reading.state[2:]
        if not self.started:
            self.controller.reset(X)
            self.psi_ref = X[4]
            self.X_ref = X.copy()
            self.X_ref[[1, 2, 3, 5]] = 0.0
            self.started = True
        share = None
        if reading.tick % cfg.formation_every == 0:
            self._protocol(reading)
            pos = reading.state[:2]
            vel = reading.state[4] * np.array([np.cos(X[4]), np.sin(X[4])])
            known = [[k, t, *p, *v, float(f)] for k, (t, p, v, f) in sorted(self.records().items())]
            share = NeighbourShare(
                reading.tick,
                reading.t,
                self.id,
                pos.copy(),
                vel,
                self.telemetry.detecting,
                self.formation,
                reading.fallen,
                np.array(known, dtype=float).reshape(-1, 7),
            )
        if reading.fallen:
            v = np.zeros(2)
        else:
            self._advance_reference(X)
            v = self.controller.step(X, self.X_ref)
        cmd = WheelCommand(reading.tick, reading.t, self.id, torques_from_v(v))
        return cmd, share

    # -- the formation protocol (eq. 4-9) --------------------------------------------
    def _team_view(self, reading: SensorReading) -> tuple[list[int], np.ndarray, np.ndarray]:
        """Ids and positions of the robots this agent knows of, itself first.

        Every robot known, directly or relayed by a neighbour (so that on a ring
        or a line every agent maps the whole team, and all reach the same map);
        a position is extrapolated by its velocity over its age; robots not heard
        of for ``stale_after`` are left out. The graph still decides who pulls whom
        in u1 (eq. 5): relayed robots enter with a_ij = 0.
        """
        t = reading.t
        ids = [self.id]
        pos = [reading.state[:2]]
        for j, (t_j, p_j, v_j, fallen) in sorted(self.records().items()):
            age = t - t_j
            if age > self.cfg.protocol.stale_after or fallen:
                continue
            ids.append(j)
            pos.append(p_j + v_j * age)
        return ids, np.array(pos), np.array([self.cfg.adjacency_row[j] for j in ids])

    def _formation_points(self, n_active: int) -> np.ndarray:
        key = (self.formation, n_active)
        if key not in self._points:
            f = self.cfg.formations[self.formation]
            heading = np.arctan2(self.cfg.target_velocity[1], self.cfg.target_velocity[0])
            self._points[key] = world_points(f.points(n_active), heading)
        return self._points[key]

    def _update_assignment(self, ids: list[int], P: np.ndarray, points: np.ndarray) -> None:
        """Theorem 3.1's map, kept unless a new one lowers L^F by ``assign_margin``."""
        best = assign(P, points)
        known = [self.assignment.get(j, -1) for j in ids]
        keep = (
            self._assignment_formation == self.formation
            and all(k >= 0 for k in known)
            and len(set(known)) == len(known)
            and all(k < len(points) for k in known)
        )
        if keep:
            old = np.array(known)
            c_old = assignment_cost(P, points, old)
            c_new = assignment_cost(P, points, best)
            if c_new >= (1.0 - self.cfg.protocol.assign_margin) * c_old:
                best = old
        self.assignment = {j: int(k) for j, k in zip(ids, best)}
        self._assignment_formation = self.formation

    def _switch_formation(self, reading: SensorReading) -> None:
        """To the least-area formation on any detection, back after ``switch_hold`` s."""
        cfg = self.cfg
        t = reading.t
        kinds = reading.detections[:, 0] if len(reading.detections) else np.zeros(0)
        detecting = bool(np.any((kinds == OBSTACLE) | (kinds == FALLEN_ROBOT)))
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

    def _protocol(self, reading: SensorReading) -> None:
        cfg, pp = self.cfg, self.cfg.protocol
        t = reading.t
        self._switch_formation(reading)
        ids, P, a_row = self._team_view(reading)
        n_fallen = sum(1 for rec in self.records().values() if rec[3])
        points = self._formation_points(max(cfg.n_agents - n_fallen, len(ids)))
        if cfg.graph == "distance":
            a_row = distance_limited(a_row, P, 0, pp.graph_radius)
        self._update_assignment(ids, P, points)
        d = points[[self.assignment[j] for j in ids]]
        target = cfg.target_start + cfg.target_velocity * t
        slot = target + d[0]
        P_i = P[0]
        # Divided by the degree so that the loop gain does not grow with the team.
        degree = max(float(a_row.sum()), 1.0)
        u1 = consensus_term(0, P - d, a_row, pp.eps) / degree
        u2 = tracking_term(P_i, slot, pp.eps)
        u3 = self._avoidance(P_i, reading, ids, P)
        V = pp.k_u * (u1 + u2 + pp.k_avoid * u3)
        if pp.feedforward:
            V = V + cfg.target_velocity
        speed = np.hypot(*V)
        if speed > pp.v_max:
            V = V * (pp.v_max / speed)
        self.V = V
        tel = self.telemetry
        tel.u1, tel.u2, tel.u3, tel.V, tel.slot = u1, u2, u3, V, slot
        tel.point = self.assignment[self.id]
        tel.error = float(np.hypot(*(P_i - slot)))

    def _avoidance(
        self, P_i: np.ndarray, reading: SensorReading, ids: list[int], P: np.ndarray
    ) -> np.ndarray:
        """u3 (eq. 8) over sensed obstacles, fallen robots and the other robots."""
        cfg, pp = self.cfg, self.cfg.protocol
        det = reading.detections
        centres, radii, R = [], [], []
        for kind, _, x, y, r in det:
            centres.append((x, y))
            radii.append(r)
            R.append(cfg.detection_radius if kind != ROBOT else pp.agent_avoid_radius)
        if not centres:
            return np.zeros(2)
        return avoidance_term(
            P_i, np.array(centres), cfg.robot_radius, np.array(radii), np.array(R), pp.avoid_limit
        )

    # -- from the planar command to the motion references -------------------------------
    def _advance_reference(self, X: np.ndarray) -> None:
        """X_ref = [p_ref, 0, v_ref, 0, psi_ref, psi_dot_ref] from the planar command V.

        psi_ref is V's direction, v_ref its component along the current heading
        (negative: backing away while facing the wrong way), p_ref integrates v_ref and stays
        within ``p_window`` of p so a blocked robot does not wind up.
        """
        pp = self.cfg.protocol
        Ts = self.cfg.control_period
        psi = float(X[4])
        ref = self.X_ref
        self.psi_ref = heading_reference(self.V, ref[4], self.psi_ref, 1e-3)
        # First-order reference filter: psi_ref and its rate. The rate feeds the
        # K[1, 5] psi_dot_ref term, whose zero cancels the slow yaw pole (-0.31).
        psi_f = self.psi_ref + (ref[4] - self.psi_ref) * self._heading_decay
        ref[5] = (psi_f - ref[4]) / Ts
        ref[4] = psi_f
        v_cmd = self.V[0] * math.cos(psi) + self.V[1] * math.sin(psi)  # signed, along the heading
        # Filtered too: a balancing robot first rolls back to accelerate
        # (non-minimum phase), by more the harder it is asked to.
        dv = (v_cmd - ref[2]) * self._speed_gain
        a_max = pp.accel_max * Ts
        ref[2] += min(max(dv, -a_max), a_max)
        p = float(X[0])
        ref[0] = min(max(ref[0] + ref[2] * Ts, p - pp.p_window), p + pp.p_window)
