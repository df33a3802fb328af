"""Free directions: which rays from a robot miss every inflated obstacle (discs exactly,
walls as chains of discs), and the first free one turning to a side. The geometry under
the navigator's rotating-ray rule (agents/navigation.py, docs/safety.md). Plain numpy."""

from __future__ import annotations

import numpy as np

TWO_PI = 2 * np.pi


def blocked_intervals(
    p: np.ndarray, centres: np.ndarray, radii: np.ndarray, reach: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Directions blocked by inflated discs for rays from ``p`` of length ``reach``.

    Returns ``(intervals, seen)``: rows [centre angle, half width] (rad) for the discs
    within reach, and the (k,) mask of those discs. A ray of length L at angle phi from
    the centre direction meets a disc (distance d, radius rho) iff phi < asin(rho / d)
    when the tangent point is within L, else phi < acos((L^2 + d^2 - rho^2) / (2 L d)).
    A robot inside an inflated disc is blocked towards it over a half plane.
    """
    delta = centres - p
    d = np.hypot(delta[:, 0], delta[:, 1])
    rho = radii
    L = np.broadcast_to(np.asarray(reach, dtype=float), d.shape)
    beta = np.arctan2(delta[:, 1], delta[:, 0])
    inside = d <= rho
    tangent_len = np.sqrt(np.maximum(d * d - rho * rho, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        full = np.arcsin(np.clip(rho / np.where(d > 0, d, 1.0), 0.0, 1.0))
        Lf = np.where(np.isfinite(L), L, 1.0)
        partial = np.arccos(np.clip((Lf * Lf + d * d - rho * rho) / (2 * Lf * d), -1.0, 1.0))
    half = np.where(tangent_len <= L, full, partial)
    half = np.where(inside, np.pi / 2, half)
    seen = inside | (d - rho < L)
    return np.column_stack([beta[seen], half[seen]]), seen


def wall_chain(
    walls: np.ndarray, rho: np.ndarray, spacing: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walls [x1, y1, x2, y2] as chains of discs of radius ``rho`` (the inflated half
    thickness), ``spacing * rho`` apart: the capsule less slivers 3 % of rho deep.

    Returns ``(centres (q, 2), radii (q,), wall (q,) index of the wall of each disc)``.
    """
    centres, radii, owner = [], [], []
    for w, ((x1, y1, x2, y2), r) in enumerate(zip(walls, rho)):
        length = float(np.hypot(x2 - x1, y2 - y1))
        k = max(2, int(np.ceil(length / max(spacing * r, 1e-3))) + 1)
        s = np.linspace(0.0, 1.0, k)
        centres.append(np.column_stack([x1 + s * (x2 - x1), y1 + s * (y2 - y1)]))
        radii.append(np.full(k, r))
        owner.append(np.full(k, w))
    if not centres:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, int)
    return np.vstack(centres), np.concatenate(radii), np.concatenate(owner)


def _contains(intervals: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(len(angles),) True where an angle lies strictly inside any interval."""
    if len(intervals) == 0:
        return np.zeros(len(angles), bool)
    off = (angles[:, None] - intervals[None, :, 0] + np.pi) % TWO_PI - np.pi
    half = intervals[None, :, 1]
    return ((np.abs(off) < half - 1e-9) | (half >= np.pi)).any(axis=1)


def first_free(
    intervals: np.ndarray, theta0: float, side: int, inset: float = 0.0
) -> tuple[float, float] | None:
    """The first direction not blocked, turning from ``theta0`` by ``side`` (+1 ccw).

    Returns (direction, turn) with the direction ``inset`` rad inside the free gap (at
    most half of it) and turn >= 0 the rotation from theta0 to the gap's edge; None if
    every direction is blocked.
    """
    if not _contains(intervals, np.array([theta0]))[0]:
        return theta0, 0.0
    edges = intervals[:, 0] + side * intervals[:, 1]
    free = ~_contains(intervals, edges)
    if not free.any():
        return None
    edges = edges[free]
    turn = (side * (edges - theta0)) % TWO_PI
    k = int(np.argmin(turn))
    edge = float(edges[k])
    # Width of the gap beyond this edge: up to the next interval's near edge.
    near = intervals[:, 0] - side * intervals[:, 1]
    gap = (side * (near - edge)) % TWO_PI
    gap = float(gap[gap > 1e-9].min()) if (gap > 1e-9).any() else TWO_PI
    return edge + side * min(inset, 0.5 * gap), float(turn[k])
