"""The distributed formation protocol of section 3.1-3.2: eq. 4-9.

Every function works on what one robot knows: its own position and the
(latest) positions its neighbours shared. Points are ``(x, y)`` pairs (tuples,
lists or rows of an array) and results are tuples of floats: these run every
protocol tick for every robot, on a handful of points, where plain floats are
an order of magnitude cheaper than small numpy arrays.
"""

from __future__ import annotations

import itertools
import math
import operator
from collections.abc import Callable, Sequence
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from agents.config import ProtocolParams
    from bus.messages import NeighbourShare

Point = tuple[float, float]
Points = Sequence[Sequence[float]]

# Up to this many formation points the optimal map is found by enumeration (in numpy
# above ENUMERATE_IN_PYTHON_UP_TO): cheaper than importing scipy.optimize (about 50 MB and
# 0.6 s) into every robot process. Larger teams use scipy's linear_sum_assignment.
ENUMERATE_IN_PYTHON_UP_TO = 4
ENUMERATE_UP_TO = 7


def prepare(n_points: int) -> None:
    """Import now what :func:`assign` needs for up to ``n_points`` (scipy for large teams).

    A robot calls it when it is built (:class:`agents.agent.RobotAgent`), so in process or
    before its process reports READY: imported at the first protocol tick, scipy.optimize
    cost seconds of CPU inside the tick when every process of a large team imported it at
    once (the plant's deadline for that tick ran out), and 0.3-0.45 s of an in-process run.
    """
    if n_points > ENUMERATE_UP_TO:
        import scipy.optimize  # noqa: F401


@cache
def _maps(m: int, n: int) -> tuple[tuple[int, ...], ...]:
    """Every one-to-one map of m robots onto n points."""
    return tuple(itertools.permutations(range(n), m))


@cache
def _pickers(m: int, n: int) -> tuple[tuple[tuple[int, ...], Callable[[list[float]], tuple]], ...]:
    """Each map of :func:`_maps` with a function that picks its m costs, in robot order,
    out of the m x n cost matrix kept row by row in one list."""
    out = []
    for mp in _maps(m, n):
        flat = [i * n + j for i, j in enumerate(mp)]
        getter = operator.itemgetter(*flat) if m > 1 else _one(flat[0] if flat else 0, m)
        out.append((mp, getter))
    return tuple(out)


def _one(index: int, m: int) -> Callable[[list[float]], tuple]:
    """A picker of one cost (``m == 1``) or of none (``m == 0``), as a tuple."""
    if m == 0:
        return lambda cost: ()
    return lambda cost: (cost[index],)


@cache
def _maps_array(m: int, n: int) -> np.ndarray:
    return np.array(_maps(m, n), dtype=np.intp).reshape(-1, m)


def _centred(P: Points) -> list[Point]:
    n = len(P)
    cx = sum(p[0] for p in P) / n
    cy = sum(p[1] for p in P) / n
    return [(p[0] - cx, p[1] - cy) for p in P]


def assign(
    positions: Points, points: Points, centred: tuple[np.ndarray, np.ndarray] | None = None
) -> list[int]:
    """The adaptive mapping of robots to formation points, Theorem 3.1 (eq. 4).

    Minimises L^F = sum_ij a_ij |dP_ij|^2, dP_ij = (P_j - P_i) - (d_j - d_i),
    over one-to-one maps. For a fully connected graph this sum equals
    2 n sum_i |(P_i - P_bar) - (d_i - d_bar)|^2 (bars: centroids), a linear
    assignment problem, solved exactly, so the map depends only on relative
    positions (eq. 4's dP) and not on labels. With fewer robots than points
    (m <= n) the robots take the m points that fit them best.

    Returns ``a`` with robot i -> point a[i]. Ties go to the first map in
    lexicographic order, the same in every process. ``centred``: :func:`centred_points` of
    ``points``, where the caller keeps it (more than ENUMERATE_IN_PYTHON_UP_TO points).
    """
    m, n = len(positions), len(points)
    if n > ENUMERATE_IN_PYTHON_UP_TO:
        Dx, Dy = centred_points(points) if centred is None else centred
        return _assign_arrays(positions, Dx, Dy, m, n)
    P = _centred(positions)
    d = _centred(points)
    # The cost matrix row by row in one list; each map's cost the same terms summed in the
    # same order (robot 0 first) by sum(), picked from it by an itemgetter.
    cost = [(px - dx) ** 2 + (py - dy) ** 2 for px, py in P for dx, dy in d]
    best, best_cost = None, math.inf
    for mp, pick in _pickers(m, n):
        c = sum(pick(cost))
        if c < best_cost:
            best, best_cost = mp, c
    return [] if best is None else list(best)  # _maps always yields: never None


def centred_points(points: Points) -> tuple[np.ndarray, np.ndarray]:
    """The formation points' x and y minus their centroid, as :func:`_assign_arrays` takes
    them (a robot keeps them while its points stay: agents/agent.py)."""
    dx, dy = [q[0] for q in points], [q[1] for q in points]
    n = len(points)
    return np.array(dx, dtype=float) - sum(dx) / n, np.array(dy, dtype=float) - sum(dy) / n


def _assign_arrays(positions: Points, Dx: np.ndarray, Dy: np.ndarray, m: int, n: int) -> list[int]:
    """:func:`assign` for more than ENUMERATE_IN_PYTHON_UP_TO points, on arrays (``Dx``,
    ``Dy``: :func:`centred_points`)."""
    # The same cost matrix, element by element the same float operations, as arrays: m x n
    # Python expressions cost more than the assignment itself for a large team. Centred as
    # _centred does (its sums in Python, in order; then each coordinate minus the centroid,
    # here in numpy: the same subtraction), from lists of floats (an array from a list of
    # pairs costs 20 us for 50 robots; zip(*pairs) and np.subtract.outer cost more too).
    px, py = [p[0] for p in positions], [p[1] for p in positions]
    Px, Py = np.array(px, dtype=float) - sum(px) / m, np.array(py, dtype=float) - sum(py) / m
    C = (Px[:, None] - Dx[None, :]) ** 2 + (Py[:, None] - Dy[None, :]) ** 2
    if n <= ENUMERATE_UP_TO:
        maps = _maps_array(m, n)
        return maps[int(np.argmin(C[np.arange(m), maps].sum(axis=1)))].tolist()
    rows, cols = _linear_sum_assignment()(C)
    out = [0] * m
    for r, c in zip(rows.tolist(), cols.tolist()):
        out[r] = c
    return out


_lsa: list[Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]] = []


def _linear_sum_assignment() -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """scipy's linear_sum_assignment, imported at its first use (large teams only: see
    ENUMERATE_UP_TO), then kept (an import statement in the function cost 4 k instructions
    at every call)."""
    if not _lsa:
        from scipy.optimize import linear_sum_assignment

        _lsa.append(linear_sum_assignment)
    return _lsa[0]


def assignment_cost(positions: Points, points: Points, a: Sequence[int]) -> float:
    """L^F of eq. 4 (squared, centred form) for the map robot i -> point a[i]."""
    P = _centred(positions)
    d = _centred([points[k] for k in a])
    return sum((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 for p, q in zip(P, d))


def soft_unit(vx: float, vy: float, eps: float) -> Point:
    """v / |v| with a boundary layer: v / max(|v|, eps).

    Eq. 5 and 6 divide by a norm that vanishes at consensus; inside a ball of
    radius eps the term becomes linear (|v| / eps), so the command is
    continuous and the robots settle instead of chattering.
    """
    n = max(math.hypot(vx, vy), eps)
    return (vx / n, vy / n)


def consensus_term(i: int, P_tilde: Points, adjacency_row: Sequence[float], eps: float) -> Point:
    """u1 of eq. 5: sum_j a_ij (P~_j - P~_i) / |P~_j - P~_i|, P~ = P - d(P)."""
    xi, yi = P_tilde[i][0], P_tilde[i][1]
    ux = uy = 0.0
    for j, (p, a) in enumerate(zip(P_tilde, adjacency_row)):
        if a and j != i:
            sx, sy = soft_unit(p[0] - xi, p[1] - yi, eps)
            ux += a * sx
            uy += a * sy
    return (ux, uy)


def tracking_term(P_i: Sequence[float], P_c: Sequence[float], eps: float) -> Point:
    """u2 of eq. 6: (P^c_i - P_i) / |P^c_i - P_i|, the virtual navigator's pull."""
    return soft_unit(P_c[0] - P_i[0], P_c[1] - P_i[1], eps)


def avoidance_term(
    P_i: Sequence[float],
    centres: Points,
    r_self: float,
    r_ob: Sequence[float],
    R: Sequence[float],
    limit: float,
) -> Point:
    """u3 of eq. 8 for every collision object k inside the detection range.

    With rho = |P_i - c_k|^2, a = (r + r_ob)^2, b = (R + r_ob)^2 and
    phi = (b - rho) / (rho - a), the penalty is m = exp(phi^2) - 1 (eq. 7, with
    the square eq. 8 implies). u3 = -grad m
         = exp(phi^2) 4 (b - a)(b - rho) / (rho - a)^3 (P_i - c_k),
    which pushes away from c_k. (Eq. 8 as printed carries a leading minus that
    would pull the robot in: read as a sign slip.) The term is zero outside
    the detection range, grows without bound at contact, and is capped at
    ``limit`` per object so one obstacle cannot produce an infinite command.
    """
    ux = uy = 0.0
    x, y = P_i[0], P_i[1]
    log_limit = math.log(limit)
    for c, rob, Rk in zip(centres, r_ob, R):
        dx, dy = x - c[0], y - c[1]
        rho = dx * dx + dy * dy
        a = (r_self + rob) ** 2
        b = (Rk + rob) ** 2
        if rho >= b:
            continue  # safety range: no action
        dist = math.sqrt(rho)
        ex, ey = (dx / dist, dy / dist) if dist > 0 else (1.0, 0.0)
        if rho <= a:
            mag = limit  # inside the obstacle range: push out at the cap
        else:
            phi = (b - rho) / (rho - a)
            # log-magnitude avoids overflow of exp(phi^2) near contact.
            log_mag = phi * phi + math.log(4 * (b - a) * (b - rho) * dist) - 3 * math.log(rho - a)
            mag = limit if log_mag > log_limit else math.exp(log_mag)
        ux += mag * ex
        uy += mag * ey
    return (ux, uy)


def target_consensus(
    t: float,
    target: tuple[float, float, float, float],
    target_t: float,
    fresh: Sequence[NeighbourShare],
    gain: float,
) -> tuple[float, float, float, float]:
    """An uninformed robot's estimate of the virtual navigator at ``t``: its estimate
    ``target`` of ``target_t`` predicted with its velocity estimate, moved towards what its
    ``fresh`` neighbours' shares estimate (each extrapolated to ``t``): first-order consensus
    tracking of the leader, ``gain`` per protocol tick (agents/agent.py _estimate_target)."""
    x, y, vx, vy = target
    dt = t - target_t
    x, y = x + vx * dt, y + vy * dt
    if fresh:
        # Informed neighbours count as much as the rest: they anchor the estimate.
        ests = [(s.target[0] + s.target[2] * (t - s.t), s.target[1] + s.target[3] * (t - s.t),
                 s.target[2], s.target[3]) for s in fresh]  # fmt: skip
        g = gain / len(ests)
        x += g * sum(e[0] - x for e in ests)
        y += g * sum(e[1] - y for e in ests)
        vx += g * sum(e[2] - vx for e in ests)
        vy += g * sum(e[3] - vy for e in ests)
    return (x, y, vx, vy)


def heading_reference(
    vx: float,
    vy: float,
    psi: float,
    psi_ref_prev: float,
    v_min: float,
    v_reverse: float = 0.5,
    hysteresis: float = 0.35,
) -> float:
    """The heading that carries the robot along the planar command V = (vx, vy).

    At cruising speed (|V| >= ``v_reverse``) the robot faces V. Slower, a
    two-wheeled robot may drive either way, so the reference is V's direction
    or its opposite, whichever is nearer to the current heading ``psi``: a
    robot slightly ahead of its point backs up instead of turning round. The
    choice keeps the previous direction unless the other is nearer by
    ``hysteresis`` rad. Below ``v_min`` the previous reference is held.
    Angles are unwrapped to the nearest turn from ``psi``.
    """
    speed = math.hypot(vx, vy)
    if speed < v_min:
        return psi_ref_prev
    ahead = psi + (math.atan2(vy, vx) - psi + math.pi) % (2 * math.pi) - math.pi
    if speed >= v_reverse:
        return ahead
    back = ahead - math.pi if ahead > psi else ahead + math.pi
    prev_forward = math.cos(psi_ref_prev - ahead) > 0
    keep, other = (ahead, back) if prev_forward else (back, ahead)
    return other if abs(other - psi) + hysteresis < abs(keep - psi) else keep


TURN_WINDOW_MIN = math.pi / 2  # rad of turn still to go above which p_window_turn holds


def position_window(protocol: ProtocolParams, free: bool, turn_to_go: float) -> tuple[float, float]:
    """How far the position reference may lag behind the robot and run ahead of it:
    ``p - back <= p_ref <= p + ahead`` (the reference chain, agents/agent.py).

    ``p_window`` both ways (anti-windup). Behind the robot p_ref pulls it back at about
    (p_ref - p) / 1.9 s (K's p / p_dot gains): right while it brakes for a barrier, but after
    a catch-up at v_max, when the robot overran its decelerating reference, that pull drops
    it well below the slot's speed and it falls 0.5-0.7 m behind the slot it had reached
    (traced, u_walls; docs/safety.md round 5): re-forming in the open (``free``) the
    reference lags by ``p_window_reform`` only. And p_ref - p is a distance along the
    heading: with more than a quarter turn still to go (``turn_to_go``, rad) the LQR would
    chase it in the new direction (a robot that braked for a disc rolled back into it while
    turning away from it; round 8), so it is held within ``p_window_turn`` both ways.
    """
    back = min(protocol.p_window, protocol.p_window_reform) if free else protocol.p_window
    ahead = protocol.p_window
    if abs(turn_to_go) > TURN_WINDOW_MIN:
        return min(back, protocol.p_window_turn), min(ahead, protocol.p_window_turn)
    return back, ahead


REFERENCE_PULLS = ("window", "filter")  # [protocol] reference_pull: see reference_window


def position_windows(protocol: ProtocolParams) -> tuple[tuple[float, float], ...]:
    """:func:`position_window`'s four answers, made once: (turn to go, free) = (no, no),
    (no, yes), (yes, no), (yes, yes), as :func:`reference_window` indexes them."""
    return tuple(position_window(protocol, free, turn)
                 for turn in (0.0, 4.0) for free in (False, True))  # fmt: skip


def lead_time(K: np.ndarray) -> float:
    """How long a position reference ahead of the robot takes to pull it along (s): at
    constant speed K's wheel row balances K[0, 0] (p_ref - p) against K[0, 2] (p_dot -
    p_dot_ref), so a lead e drives the robot about e / (K[0, 2] / K[0, 0]) faster than
    its speed reference (1.92 s for the paper's K and for python-control's lqr). 0 when
    K holds no such pull (no position gain, or gains of opposite signs)."""
    k_p, k_v = float(K[0][0]), float(K[0][2])
    lead = k_v / k_p if k_p != 0.0 else 0.0
    return lead if 0.0 < lead < math.inf else 0.0


def reference_window(
    windows: tuple[tuple[float, float], ...],
    turn_to_go: float,
    free: bool,
    near: bool,
    lo: float,
    hi: float,
    v_ref: float,
    lead_s: float,
) -> tuple[float, float]:
    """(back, ahead): ``p - back <= p_ref <= p + ahead`` at this tick (``back`` or ``ahead``
    negative: p_ref must be ahead of p, or behind it).

    :func:`position_window`'s answer (``windows``, :func:`position_windows`). With
    ``[protocol] reference_pull = "filter"`` (``lead_s`` > 0; the agent passes 0 for
    "window", the default), near barriers (``near``: the filter holds rows) also the speed
    the reference then drives the robot at, about v_ref + (p_ref - p) / ``lead_s``
    (:func:`lead_time`), is held within the speeds along the heading the filter allows,
    ``lo <= v <= hi``, as far as the window lets it. Without that, a robot whose reference
    ran ahead before the filter slowed it keeps closing in at the lead's pull while its
    speed command is 0 (traced: 0.3 m/s into a neighbour while V was 0.02 m/s), and one
    that overran a braking v_ref is not pulled back harder (docs/safety.md, round 13).
    """
    back, ahead = windows[(2 if abs(turn_to_go) > TURN_WINDOW_MIN else 0) + free]
    if near and lead_s > 0.0 and lo <= hi:
        fast = (hi - v_ref) * lead_s  # p_ref - p at which the pull reaches hi
        slow = (lo - v_ref) * lead_s  # and lo
        upper = fast if fast < ahead else ahead  # min(ahead, fast), as comparisons
        lower = slow if slow > -back else -back  # max(-back, slow)
        # Each kept within the window: where the two do not meet, its bound nearest them.
        upper = -back if upper < -back else upper
        lower = ahead if lower > ahead else lower
        return -lower, upper
    return back, ahead
