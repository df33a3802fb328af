"""Distances between points and segments on plain floats: what the navigator's quick look
and the contacts ask per object, per protocol tick. Typed and in the compiled build
(formation.compiled.HOT_MODULES): a compiled caller runs them as C on doubles, where the
untyped functions of model.geometry cost it an interpreted call each (2 % of a compiled
paper run's instructions, by callgrind). model.geometry re-exports them."""

from __future__ import annotations

import math


def point_segment_distance(
    px: float, py: float, ax: float, ay: float, bx: float, by: float
) -> float:
    """Distance from (px, py) to the segment a-b (a point if a == b)."""
    abx, aby = bx - ax, by - ay
    len2 = abx * abx + aby * aby
    t = 0.0 if len2 <= 0 else min(max(((px - ax) * abx + (py - ay) * aby) / len2, 0.0), 1.0)
    return math.hypot(px - ax - t * abx, py - ay - t * aby)


def orient(px: float, py: float, qx: float, qy: float, rx: float, ry: float) -> float:
    """Twice the signed area of the triangle p, q, r (> 0: r left of p -> q)."""
    return (qx - px) * (ry - py) - (qy - py) * (rx - px)


def segment_distance(
    ax: float, ay: float, bx: float, by: float, cx: float, cy: float, dx: float, dy: float
) -> float:
    """Distance between the segments a-b and c-d (0 if they cross)."""
    o1, o2 = orient(ax, ay, bx, by, cx, cy), orient(ax, ay, bx, by, dx, dy)
    o3, o4 = orient(cx, cy, dx, dy, ax, ay), orient(cx, cy, dx, dy, bx, by)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return 0.0
    return min(
        point_segment_distance(ax, ay, cx, cy, dx, dy),
        point_segment_distance(bx, by, cx, cy, dx, dy),
        point_segment_distance(cx, cy, ax, ay, bx, by),
        point_segment_distance(dx, dy, ax, ay, bx, by),
    )
