"""The distributed formation protocol of section 3.1-3.2: eq. 4-9.

Every function works on what one robot knows: its own position and the
(latest) positions its neighbours shared. Plain numpy arrays in, arrays out.
"""

from __future__ import annotations

import itertools
import math
from functools import cache

import numpy as np

# Up to this many formation points the optimal map is found by enumeration: cheaper than
# importing scipy.optimize (about 50 MB and 0.6 s) into every robot process.
ENUMERATE_UP_TO = 7


@cache
def _maps(m: int, n: int) -> np.ndarray:
    """Every one-to-one map of m robots onto n points, as rows of point indices."""
    return np.array(list(itertools.permutations(range(n), m)), dtype=np.intp).reshape(-1, m)


def assign(positions: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The adaptive mapping of robots to formation points, Theorem 3.1 (eq. 4).

    Minimises L^F = sum_ij a_ij |dP_ij|^2, dP_ij = (P_j - P_i) - (d_j - d_i),
    over one-to-one maps. For a fully connected graph this sum equals
    2 n sum_i |(P_i - P_bar) - (d_i - d_bar)|^2 (bars: centroids), a linear
    assignment problem that ``linear_sum_assignment`` solves exactly, so the
    map depends only on relative positions (eq. 4's dP) and not on labels.
    With fewer robots than points (``positions`` has m <= n rows) the robots
    take the m points that fit them best.

    Returns ``a`` with robot i -> point a[i].
    """
    P = positions - positions.mean(axis=0)
    d = points - points.mean(axis=0)
    cost = ((P[:, None, :] - d[None, :, :]) ** 2).sum(axis=2)
    m, n = cost.shape
    if n <= ENUMERATE_UP_TO:
        maps = _maps(m, n)
        return maps[int(np.argmin(cost[np.arange(m), maps].sum(axis=1)))].astype(int)
    from scipy.optimize import linear_sum_assignment  # large teams only (see ENUMERATE_UP_TO)

    rows, cols = linear_sum_assignment(cost)
    out = np.empty(m, dtype=int)
    out[rows] = cols
    return out


def assignment_cost(positions: np.ndarray, points: np.ndarray, a: np.ndarray) -> float:
    """L^F of eq. 4 (squared, centred form) for the map robot i -> point a[i]."""
    P = positions - positions.mean(axis=0)
    d = points[a] - points[a].mean(axis=0)
    return float(((P - d) ** 2).sum())


def soft_unit(v: np.ndarray, eps: float) -> np.ndarray:
    """v / |v| with a boundary layer: v / max(|v|, eps).

    Eq. 5 and 6 divide by a norm that vanishes at consensus; inside a ball of
    radius eps the term becomes linear (|v| / eps), so the command is
    continuous and the robots settle instead of chattering.
    """
    n = np.sqrt((v * v).sum(axis=-1, keepdims=True))
    return v / np.maximum(n, eps)


def consensus_term(
    i: int, P_tilde: np.ndarray, adjacency_row: np.ndarray, eps: float
) -> np.ndarray:
    """u1 of eq. 5: sum_j a_ij (P~_j - P~_i) / |P~_j - P~_i|, P~ = P - d(P)."""
    diff = P_tilde - P_tilde[i]
    return (adjacency_row[:, None] * soft_unit(diff, eps)).sum(axis=0)


def tracking_term(P_i: np.ndarray, P_c: np.ndarray, eps: float) -> np.ndarray:
    """u2 of eq. 6: (P^c_i - P_i) / |P^c_i - P_i|, the virtual navigator's pull."""
    return soft_unit(P_c - P_i, eps)


def avoidance_term(
    P_i: np.ndarray,
    centres: np.ndarray,
    r_self: float,
    r_ob: np.ndarray,
    R: np.ndarray,
    limit: float,
) -> np.ndarray:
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
    total = np.zeros(2)
    for c, rob, Rk in zip(centres, r_ob, R):
        delta = P_i - c
        rho = float(delta @ delta)
        a = (r_self + rob) ** 2
        b = (Rk + rob) ** 2
        if rho >= b:
            continue  # safety range: no action
        dist = np.sqrt(rho)
        direction = delta / dist if dist > 0 else np.array([1.0, 0.0])
        if rho <= a:
            total += limit * direction  # inside the obstacle range: push out at the cap
            continue
        phi = (b - rho) / (rho - a)
        # log-magnitude avoids overflow of exp(phi^2) near contact.
        log_mag = phi * phi + np.log(4 * (b - a) * (b - rho) * dist) - 3 * np.log(rho - a)
        mag = limit if log_mag > np.log(limit) else float(np.exp(log_mag))
        total += mag * direction
    return total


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
    Angles are unwrapped to the nearest turn from ``psi``. (Scalar: it runs
    every control tick.)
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
