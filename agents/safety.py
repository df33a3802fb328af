"""A control-barrier-function safety filter on the planar velocity command (eq. 9's V).

Each agent filters its own command from what it senses and hears, nothing global
(the barrier certificates of the Robotarium, Wang, Ames and Egerstedt 2017, and of
ChoiRbot): it solves

    min |V - V_nom|^2  s.t.  dh_k/dt >= -alpha(h_k) for every sensed object k,  |V| <= v_max

a QP in two variables, with alpha(h) = gamma h. The barrier of object k (centre c,
radius r_k, velocity v_k) is

    h_k = |p - c| - (r + r_k + margin) - D(closing speed),  D(s) = lag s + s^2 / (2 decel),

the clearance left once the robot's stopping distance is paid for: a balancing robot's
velocity follows its command late (agents/agent.py ``_advance_reference``: a 0.2 s
speed filter, a 1 m/s^2 rate limit, then the non-minimum-phase LQR loop), and D(s)
bounds how far it still travels once told to stop (docs/safety.md, "Margin", has the
measured figures). The closing speed is taken from the velocity the robot is already
committed to (:meth:`SafetyFilter.committed_velocity`). With n the unit normal from the
object to the robot, dh/dt = n . (V - v_k) for a robot that follows V, so each barrier
is one linear constraint on V; :meth:`SafetyResult.speed_interval` carries it over to
the speed along the robot's heading, which is what a two-wheeled robot can follow.

Robot-robot barriers are shared: a robot that runs this filter too takes half,
    n . V_i >= 1/2 n . (v_i + v_j) - 1/2 alpha(h_ij),
with the velocities it measures and hears (both robots use the same two), so the
two halves add up to the full barrier; a robot of unknown velocity, a fallen robot,
an obstacle and a wall get the whole responsibility.

Never raises on geometry: an infeasible set first gets one slack shared by the robot
constraints (obstacles and walls stay hard), then, if it is still infeasible, a
heavily weighted slack on the obstacles too (the least-violating command).

Solver: DAQP (dual active set for small dense QPs, MIT; benchmarks/bench_safety.py
and docs/safety.md compare it with quadprog, OSQP, Clarabel, ProxQP, PIQP and
qpsolvers): the fastest measured (about 18 us per solve), 0.7 ms to import, 0.4 MB,
no scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import daqp
import numpy as np

from model.geometry import WALL, wall_as_discs

# Detection kinds (bus.messages.Detected): 3 (a robot without a brain) is an obstacle here.
OBSTACLE, ROBOT, FALLEN_ROBOT = 0, 1, 2
_INF = 1e30  # DAQP's "no lower bound"
BOXED_RULES = ("obstacle", "share")  # SafetyParams.boxed
# The modes in which the filter relaxed barriers, the milder first (formation.history's
# AgentSample.relaxed is 1 + the index: robot barriers, then obstacle barriers too).
RELAXED_MODES = ("robot_slack", "least_violation")


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the filter (``[protocol.safety]``, docs/safety.md)."""

    gamma: float = 1.0  # 1/s: dh/dt >= -gamma h
    margin: float = 0.1  # m: clearance kept on top of the radii (obstacles, walls)
    robot_margin: float = 0.2  # m: the same between two moving robots (both lag)
    lag: float = 0.65  # s: reaction part of the stopping distance (measured, docs/safety.md)
    decel: float = 1.0  # m/s^2: braking part of it (agents/agent.py accel_max)
    escape: float = 0.3  # m/s: the fastest retreat a violated robot barrier (h < 0) asks for
    obstacle_escape: float = 1.0  # m/s: the same for obstacles and walls
    accel_lead: float = 0.5  # s: the stopping distance is taken from v + accel_lead dv/dt
    accel_max: float = 2.0  # m/s^2: bound of that acceleration estimate
    period: float = 0.05  # s between filter calls (the protocol period), for dv/dt
    v_max: float = 2.0  # m/s: |V| <= v_max (an inscribed polygon)
    robot_share: float = 0.5  # responsibility for a robot-robot barrier with a robot heard of
    # A robot that says it is boxed in (NeighbourShare.boxed): "obstacle" (standing, the
    # whole barrier) or "share" (as any robot heard of).
    boxed: str = "obstacle"
    speed_sides: int = 16  # sides of the polygon inscribed in |V| = v_max
    robot_slack_weight: float = 1e3  # cost of violating robot barriers when infeasible
    obstacle_slack_weight: float = 1e6  # cost of violating obstacle barriers, last resort

    def __post_init__(self):
        for name in ("gamma", "decel", "v_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"safety.{name}: must be > 0, got {getattr(self, name)}")
        for name in ("margin", "lag"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"safety.{name}: must be >= 0, got {getattr(self, name)}")
        if self.boxed not in BOXED_RULES:
            raise ValueError(f"safety.boxed: must be one of {', '.join(BOXED_RULES)}, got "
                             f"{self.boxed!r}")  # fmt: skip
        if not 0 < self.robot_share <= 1:
            raise ValueError(f"safety.robot_share: must be in (0, 1], got {self.robot_share}")
        if self.speed_sides < 4:
            raise ValueError(f"safety.speed_sides: must be >= 4, got {self.speed_sides}")


# One object the filter sees, as plain floats: centre, radius, velocity, kind, id, and this
# robot's share of the barrier (1: all of it). The filter's hot path works on these.
Obj = tuple[float, float, float, float, float, int, int, float]


@dataclass(frozen=True)
class Sensed:
    """The objects one agent filters against, one row each (the array form of a list of
    :data:`Obj`, for tests and the navigator's gap search).

    ``kinds`` and ``ids`` as in the detection rows (0 obstacle, 1 robot, 2 fallen robot,
    4 wall); ``share`` is this robot's responsibility for the barrier (1: all of it).
    """

    centres: np.ndarray  # (k, 2)
    radii: np.ndarray  # (k,)
    velocities: np.ndarray  # (k, 2)
    kinds: np.ndarray  # (k,) int
    ids: np.ndarray  # (k,) int
    share: np.ndarray  # (k,)

    def __len__(self) -> int:
        return len(self.radii)

    @staticmethod
    def empty() -> Sensed:
        z = np.zeros(0)
        return Sensed(np.zeros((0, 2)), z, np.zeros((0, 2)), z.astype(int), z.astype(int), z)

    @staticmethod
    def from_rows(rows: list[Obj]) -> Sensed:
        if not rows:
            return Sensed.empty()
        a = np.array(rows, dtype=float).reshape(-1, 8)
        return Sensed(a[:, 0:2].copy(), a[:, 2].copy(), a[:, 3:5].copy(), a[:, 5].astype(int),
                      a[:, 6].astype(int), a[:, 7].copy())  # fmt: skip

    def rows(self) -> list[Obj]:
        return [
            (cx, cy, r, vx, vy, int(k), int(i), s)
            for (cx, cy), r, (vx, vy), k, i, s in zip(
                self.centres.tolist(), self.radii.tolist(), self.velocities.tolist(),
                self.kinds.tolist(), self.ids.tolist(), self.share.tolist(),
            )
        ]  # fmt: skip


def sensed_from_detections(
    detections: np.ndarray,
    robot_velocities: dict[int, np.ndarray] | None = None,
    obstacle_velocities: dict[int, np.ndarray] | None = None,
    robot_share: float = 0.5,
) -> Sensed:
    """:class:`Sensed` from SensorReading rows [kind, id, x, y, r] (walls as their closest
    point, model.geometry.wall_detection_rows) and what the agent heard.

    A robot whose velocity is in ``robot_velocities`` (its latest share) gets
    ``robot_share``; one not heard of gets the whole barrier with velocity 0, a fallen
    one likewise. ``obstacle_velocities`` maps a moving obstacle's id to its velocity.
    """
    det = np.asarray(detections, dtype=float).reshape(-1, 5)
    k = len(det)
    kinds = det[:, 0].astype(int)
    ids = det[:, 1].astype(int)
    vel = np.zeros((k, 2))
    share = np.ones(k)
    robot_velocities = robot_velocities or {}
    obstacle_velocities = obstacle_velocities or {}
    for row in range(k):
        if kinds[row] == ROBOT and ids[row] in robot_velocities:
            vel[row] = robot_velocities[ids[row]]
            share[row] = robot_share
        elif kinds[row] == OBSTACLE and ids[row] in obstacle_velocities:
            vel[row] = obstacle_velocities[ids[row]]
    return Sensed(det[:, 2:4].copy(), det[:, 4].copy(), vel, kinds, ids, share)


def sensed_walls(point: np.ndarray, walls: np.ndarray, thickness: np.ndarray) -> Sensed:
    """Walls as barrier objects: each one's closest point, radius thickness / 2."""
    discs, _ = wall_as_discs(point, walls, thickness)
    m = len(discs)
    ids = np.arange(m)
    return Sensed(discs[:, :2], discs[:, 2], np.zeros((m, 2)), np.full(m, WALL), ids, np.ones(m))


Rows = list[tuple[float, float]]  # barrier rows a (a . V <= b)


@dataclass
class SafetyResult:
    """What the filter did at one protocol tick (plain floats)."""

    V: tuple[float, float]  # the command to follow
    active: bool  # False: V is V_nom unchanged
    mode: str  # "nominal", "filtered", "robot_slack" or "least_violation"
    active_constraints: list[tuple[int, int]] = field(default_factory=list)  # (kind, id)
    min_barrier: float = math.inf  # smallest h_k (m)
    A: Rows = field(default_factory=list)  # barrier rows: A V <= b
    b: list[float] = field(default_factory=list)
    # Per row: a barrier with a robot that takes its share (the QP relaxes these first);
    # the others (obstacles, walls, robots this one takes whole) are hard. Empty: all hard.
    shared: list[bool] = field(default_factory=list)

    def speed_interval(self, heading: float) -> tuple[float, float]:
        """The speeds s along ``heading`` for which s (cos, sin)(heading) meets every barrier.

        A two-wheeled robot moves along its heading, not along V: while it turns towards
        V, the agent clips its speed reference into this interval (docs/safety.md).
        (lo, hi) with lo <= 0 <= hi when standing still is safe; if the barriers leave
        no such speed, the one that violates them least, the hard rows first, as (s, s).
        """
        shared = self.row_shared()
        order = sorted(range(len(self.b)), key=shared.__getitem__)  # hard rows first
        return speed_interval([self.A[k] for k in order], [self.b[k] for k in order], heading,
                              len(order) - sum(shared))  # fmt: skip

    def binding_rows(self, v_max: float) -> tuple[list[tuple[float, float, float]], int]:
        """The rows (ax, ay, b) that can bind a speed |s| <= v_max along some heading
        (|a| = 1, so a row with b >= v_max never does), hard rows first, and how many of
        them are hard: what the agent clips against at every control tick."""
        hard: list[tuple[float, float, float]] = []
        soft: list[tuple[float, float, float]] = []
        for (ax, ay), bk, sh in zip(self.A, self.b, self.row_shared()):
            if bk < v_max:
                (soft if sh else hard).append((ax, ay, bk))
        return hard + soft, len(hard)

    def row_shared(self) -> list[bool]:
        """:attr:`shared`, one flag per row (all hard when it was not given)."""
        return self.shared or [False] * len(self.b)


def speed_interval(A, b, heading: float, n_hard: int | None = None) -> tuple[float, float]:
    """See :meth:`SafetyResult.speed_interval`; the first ``n_hard`` rows are the hard ones
    (None: all). Plain floats: it runs every control tick."""
    c, s = math.cos(heading), math.sin(heading)
    rows = list(zip(_as_rows(A), _as_list(b)))
    lo, hi, violated = _bounds(rows, c, s)
    if violated or lo > hi:
        return _least_violating(rows, c, s, lo, hi, len(rows) if n_hard is None else n_hard)
    return lo, hi


def _bounds(
    rows: list[tuple[tuple[float, float], float]], c: float, s: float
) -> tuple[float, float, bool]:
    """(lo, hi, violated): the speeds along (c, s) that meet every row; violated if a row
    across the heading is broken whatever the speed."""
    lo, hi, violated = -math.inf, math.inf, False
    for (ax, ay), bk in rows:
        a = ax * c + ay * s
        if a > 1e-12:
            hi = min(hi, bk / a)
        elif a < -1e-12:
            lo = max(lo, bk / a)
        elif bk < 0:
            violated = True
    return lo, hi, violated


def _least_violating(
    rows: list[tuple[tuple[float, float], float]], c: float, s: float, lo: float, hi: float,
    n_hard: int,
) -> tuple[float, float]:  # fmt: skip
    """No speed along (c, s) meets every row: the one that violates them least, as (v, v).

    The hard rows (obstacles, walls, robots taken whole: the first ``n_hard``) come first, as
    in the QP's "robot_slack" mode: where some speed meets them all, the choice stays among
    those speeds, and only the rows of robots that take their share are violated (those
    robots back away too). A jammed robot that traded a disc's row for a robot's drove into
    the disc: traced, docs/safety.md round 15."""
    if n_hard < len(rows):
        lo_h, hi_h, violated_h = _bounds(rows[:n_hard], c, s)
        if violated_h or lo_h > hi_h:  # the hard rows alone leave no speed: those first
            return _least_violating(rows[:n_hard], c, s, lo_h, hi_h, n_hard)
    else:
        lo_h, hi_h = -math.inf, math.inf
    cands = [0.0] + [v for v in (lo, hi, 0.5 * (lo + hi), lo_h, hi_h) if math.isfinite(v)]
    cands = [min(max(v, lo_h), hi_h) for v in cands]

    def worst(v: float) -> float:
        return max((ax * c + ay * s) * v - bk for (ax, ay), bk in rows)

    v = min(cands, key=worst)
    return v, v


def _as_rows(A) -> Rows:
    return [(r[0], r[1]) for r in A.tolist()] if isinstance(A, np.ndarray) else A


def _as_list(b) -> list[float]:
    return b.tolist() if isinstance(b, np.ndarray) else b


def stopping_distance(closing, lag: float, decel):
    """How far a robot closing at ``closing`` m/s still travels once told to stop.

    D(s) = lag s + s^2 / (2 decel) for s > 0 (0 when opening): the reaction of the
    reference filter and the balancing loop (a balancing robot first rolls forward to
    lean back), then braking at ``decel``. Measured on the paper's robot (docs/safety.md):
    0.44 m from 0.5 m/s, 1.09 m from 1 m/s, 3.0 m from 2 m/s; lag 0.6 s and decel 1 m/s^2
    fit those within 0.1 m. Floats or arrays.
    """
    if isinstance(closing, int | float):
        s = max(float(closing), 0.0)
        return lag * s + s * s / (2 * decel)
    s = np.maximum(np.asarray(closing, dtype=float), 0.0)
    return lag * s + s * s / (2 * decel)


def barrier_floats(
    p: tuple[float, float],
    v_self: tuple[float, float],
    r_self: float,
    objects: list[Obj],
    params: SafetyParams,
    v_ahead: tuple[float, float] | None = None,
) -> tuple[Rows, list[float], list[float]]:
    """The barrier constraints a_k . V <= b_k of every object, and the barriers h_k.

    n_k . V >= (1 - s_k) n_k . v_self + s_k n_k . v_k - s_k alpha(h_k), with s_k the
    robot's share (1 for obstacles and walls) and alpha(h) = gamma h, bounded below by
    -escape (robots) or -obstacle_escape: once the stopping distance no longer fits
    (h < 0) a fast retreat does not stop the robot sooner (the reference chain brakes at
    its rate limit), and asking for one only makes a robot in a corner or pressed between
    others infeasible (two walls each asking for 1.5 m/s away is more than v_max), the
    least-violating commands then jumping from tick to tick. From an obstacle the retreat
    may be fast enough (above v_reverse) to turn the robot away: its approach becomes an
    arc, which stops it closer than braking straight (measured: tests/test_safety.py).
    Two robots that share a barrier both brake, so their stopping distance uses twice
    the deceleration. Plain floats: a handful of objects per protocol tick.
    """
    px, py = p
    vsx, vsy = v_self
    vax, vay = v_ahead if v_ahead is not None else v_self  # the stopping distance's velocity
    gamma, lag = params.gamma, params.lag
    # per object below: the shared barrier's or the whole one's (the same products)
    decel_shared, decel_whole = params.decel * 2.0, params.decel * 1.0
    escape_shared, escape_whole = -params.escape, -params.obstacle_escape
    robot_margin, margin_other = params.robot_margin, params.margin
    A: Rows = []
    b: list[float] = []
    h: list[float] = []
    for cx, cy, rk, vx, vy, kind, _, s in objects:
        dx, dy = px - cx, py - cy
        d = math.hypot(dx, dy)
        if d > 1e-12:
            nx, ny = dx / d, dy / d
        else:  # on its centre: any way out
            nx, ny = 1.0, 0.0
        closing = -((vax - vx) * nx + (vay - vy) * ny)
        margin = robot_margin if kind == ROBOT else margin_other
        shared = s < 1.0
        decel = decel_shared if shared else decel_whole
        c = 0.0 if 0.0 > closing else closing  # max(closing, 0.0), the same choice on NaN
        hk = d - (r_self + rk + margin) - (lag * c + c * c / (2 * decel))
        alpha = gamma * hk
        floor = escape_shared if shared else escape_whole
        if floor > alpha:  # max(gamma * hk, floor)
            alpha = floor
        A.append((-nx, -ny))
        b.append(s * alpha - (1 - s) * (nx * vsx + ny * vsy) - s * (nx * vx + ny * vy))
        h.append(hk)
    return A, b, h


def barrier_rows(
    p: np.ndarray,
    v_self: np.ndarray,
    r_self: float,
    objects: Sensed,
    params: SafetyParams,
    v_ahead: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`barrier_floats` as arrays ``A (k, 2)``, ``b (k,)``, ``h (k,)``."""
    A, b, h = barrier_floats(_pair(p), _pair(v_self), r_self, objects.rows(), params,
                             None if v_ahead is None else _pair(v_ahead))  # fmt: skip
    return np.array(A, dtype=float).reshape(-1, 2), np.array(b, dtype=float), np.array(h)


def _pair(v) -> tuple[float, float]:
    return float(v[0]), float(v[1])


class SafetyFilter:
    """One agent's filter: ``filter(p, v_self, V_nom, objects)`` at every protocol tick."""

    def __init__(self, r_self: float, params: SafetyParams = SafetyParams()):
        if not r_self > 0:
            raise ValueError(f"safety: robot radius must be > 0, got {r_self}")
        self.r_self = float(r_self)
        self.params = params
        k = np.arange(params.speed_sides)
        ang = 2 * np.pi * k / params.speed_sides
        self._speed_A = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self._speed_b = np.full(
            params.speed_sides, params.v_max * np.cos(np.pi / params.speed_sides)
        )
        self.reset()

    def reset(self) -> None:
        """Forget the last velocity (the acceleration estimate starts again)."""
        self._v_prev: tuple[float, float] | None = None

    def committed_velocity(self, v_self, heading: float | None = None) -> tuple[float, float]:
        """The velocity the robot is already committed to: v + accel_lead * dv/dt.

        A balancing robot that has been accelerating keeps accelerating for a while after
        its command drops (its speed lags the rate-limited reference by about
        ``accel_lead`` times its acceleration), so the stopping distance is taken from
        this, not from the measured velocity. dv/dt is differenced over ``period``. Given
        the robot's ``heading`` (a two-wheeled robot moves along it), only its speed is
        differenced and the lead is along the heading: turning is not an acceleration
        that commits it to anything (differencing the velocity vector of a robot that
        turns gives a phantom acceleration sideways, and the barriers jump).
        """
        pp = self.params
        vx, vy = _pair(v_self)
        if heading is not None:
            c, s = math.cos(heading), math.sin(heading)
            speed = vx * c + vy * s
            prev, self._v_prev = self._v_prev, (speed, 0.0)
            if prev is None or pp.accel_lead == 0:
                return vx, vy
            a = min(max((speed - prev[0]) / pp.period, -pp.accel_max), pp.accel_max)
            return (speed + pp.accel_lead * a) * c, (speed + pp.accel_lead * a) * s
        prev, self._v_prev = self._v_prev, (vx, vy)
        if prev is None or pp.accel_lead == 0:
            return vx, vy
        ax, ay = (vx - prev[0]) / pp.period, (vy - prev[1]) / pp.period
        norm = math.hypot(ax, ay)
        if norm > pp.accel_max:
            ax, ay = ax * (pp.accel_max / norm), ay * (pp.accel_max / norm)
        return vx + pp.accel_lead * ax, vy + pp.accel_lead * ay

    def filter(
        self, p, v_self, V_nom, objects: Sensed | list[Obj], heading: float | None = None
    ) -> SafetyResult:
        """The safe command closest to ``V_nom``, given the robot's position ``p``, its
        measured planar velocity ``v_self``, the sensed ``objects`` (a :class:`Sensed`
        or a list of :data:`Obj`) and, for a two-wheeled robot, its ``heading``
        (:meth:`committed_velocity`). A safe ``V_nom`` costs a few floats per object: no
        numpy, no QP."""
        pp = self.params
        objs = objects.rows() if isinstance(objects, Sensed) else objects
        Vx, Vy = _pair(V_nom)
        if not (math.isfinite(Vx) and math.isfinite(Vy)):
            Vx = Vy = 0.0  # a broken nominal command: stand still, safely filtered below
        v_self = _pair(v_self)
        v_ahead = self.committed_velocity(v_self, heading)
        A, b, h = barrier_floats(_pair(p), v_self, self.r_self, objs, pp, v_ahead)
        shared = [o[7] < 1.0 for o in objs]
        min_h = min(h, default=math.inf)
        nominal = math.hypot(Vx, Vy) <= pp.v_max
        if nominal:
            for (ax, ay), bk in zip(A, b):
                if not ax * Vx + ay * Vy <= bk + 1e-9:
                    nominal = False
                    break
        if nominal:
            return SafetyResult((Vx, Vy), False, "nominal", [], min_h, A, b, shared)
        A_np, b_np = np.array(A, dtype=float).reshape(-1, 2), np.array(b, dtype=float)
        is_robot = np.array(shared, dtype=bool)
        V, mode = self._solve(np.array([Vx, Vy]), A_np, b_np, is_robot)
        tight = A_np @ V >= b_np - 1e-6
        active = [(int(objs[i][5]), int(objs[i][6])) for i in np.flatnonzero(tight)]
        return SafetyResult((float(V[0]), float(V[1])), True, mode, active, min_h, A, b, shared)

    # -- the QP, with graceful degradation ---------------------------------------------------
    def _solve(
        self, V_nom: np.ndarray, A: np.ndarray, b: np.ndarray, is_robot: np.ndarray
    ) -> tuple[np.ndarray, str]:
        pp = self.params
        V = _qp(np.eye(2), -V_nom, A, b)
        if V is not None and float(np.hypot(*V)) > pp.v_max * (1 + 1e-9):
            V = _qp(
                np.eye(2), -V_nom, np.vstack([A, self._speed_A]), np.concatenate([b, self._speed_b])
            )
        if V is not None:
            return V, "filtered"
        # Infeasible: one slack t >= 0 on the robot barriers (a V - t <= b), then on all.
        for mode, soft in (("robot_slack", is_robot), ("least_violation", np.ones(len(b), bool))):
            if mode == "robot_slack" and not soft.any():
                continue
            x = self._solve_soft(V_nom, A, b, soft, is_robot)
            if x is not None:
                return x, mode
        return np.zeros(2), "least_violation"  # unreachable in practice: V = 0, t large is feasible

    def _solve_soft(self, V_nom, A, b, soft, is_robot) -> np.ndarray | None:
        """min |V - V_nom|^2 + w_r t_r^2 + w_o t_o^2 with slacks t_r (robots), t_o (others)."""
        pp = self.params
        m = len(b)
        soft_obst = soft & ~is_robot
        cols = 2 + 1 + int(soft_obst.any())
        G = np.zeros((m + pp.speed_sides + cols - 2, cols))
        G[:m, :2] = A
        G[:m, 2] = -(soft & is_robot).astype(float)
        if cols == 4:
            G[:m, 3] = -soft_obst.astype(float)
        G[m : m + pp.speed_sides, :2] = self._speed_A
        hb = np.concatenate([b, self._speed_b, np.zeros(cols - 2)])
        for j in range(2, cols):  # t >= 0
            G[m + pp.speed_sides + j - 2, j] = -1.0
        H = np.diag([1.0, 1.0, pp.robot_slack_weight, pp.obstacle_slack_weight][:cols])
        f = np.zeros(cols)
        f[:2] = -V_nom
        x = _qp(H, f, G, hb)
        return None if x is None else x[:2]


def _qp(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """min 1/2 x'Hx + f'x s.t. A x <= b with DAQP; None if infeasible or failed."""
    if len(b) == 0:
        return np.linalg.solve(H, -f)
    try:
        x, _, flag, _ = daqp.solve(H, f, np.ascontiguousarray(A), b, np.full(len(b), -_INF))
    except Exception:  # a solver error must not take the robot down: treat as infeasible
        return None
    if flag < 1 or not np.isfinite(x).all():
        return None
    return np.asarray(x, dtype=float)
