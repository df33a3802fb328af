"""Ordered passage: in the line formation a robot follows the trail its predecessor drove.

Local rules (u3, the filter, the navigator's gap search) do not get 5-8 robots through a
staggered field of narrow gaps: robots take the same gaps at once, meet in pockets between
three discs and weave without progress (docs/safety.md, "What remains weak"). The line
formation (agents/formations.py ``line``) is a single file along the direction of travel,
so its slot order is an order of passage that every agent knows (the assignment of
Theorem 3.1): the robot on point k follows the robot on point k - 1. A path that robot
drove is free of obstacles, so the file takes the gaps one after the other.

What changes (docs/safety.md, "Round 5: ordered passage"): for a robot that is not at the
head of the file, the reference P^c_i that u2 (eq. 6) tracks is no longer its slot but a
point of its predecessor's trail, and the speed is the trail's instead of eq. 9's
v_target + k_u (...):

    V = v_trail u2(P_aim),   u2(P_aim) = (P_aim - P_i) / max(|P_aim - P_i|, eps)

with P_aim the point ``lookahead`` m (arc length) ahead of the robot's projection on the
trail, v_trail = clip(|v_pred| + gap_gain g, 0, |v_pred| + catch_up) and
g = min(s_pred - spacing - s_i, |P_pred - P_i| - spacing): how far the robot is behind
the point one ``spacing`` behind its predecessor along the trail (and never closer than a
spacing in a straight line). u1 (eq. 5) and u3 (eq. 8) are left out while it follows:
the trail replaces the formation's offsets, and u3 is what held followers in front of the
gap the trail goes through (the CBF filter still keeps every barrier). Loops in a trail
(a robot that went back and forth before finding its way) are cut. The head of the file,
and a robot whose predecessor is not heard or whose trail is farther than ``max_offset``,
track their slot as before. While the file passes, the assignment (its order) is kept.

Distributed: the trail is made of the positions the predecessor shared (its own
NeighbourShare or a neighbour's relay), which every agent receives each protocol tick
anyway; no message field is added. Plain floats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PASSAGES = ("trail", "none")  # [protocol] passage


@dataclass(frozen=True)
class PassageParams:
    """Parameters of the trail follower (``[protocol.trail]``, with ``passage = "trail"``)."""

    lookahead: float = 1.0  # m of arc length ahead of the robot's projection: where it aims
    gap_gain: float = 0.5  # 1/s: speed added per metre the robot is behind its trail point
    catch_up: float = 0.75  # m/s: at most this faster than the predecessor
    min_step: float = 0.1  # m between two trail points
    loop_cut: float = 1.0  # m: a trail that comes back this close to itself ...
    loop_arc: float = 2.0  # m: ... after at least this much arc length is cut short there
    keep_s: float = 60.0  # s: trail points older than this are dropped
    max_offset: float = 15.0  # m: a robot farther than this from the trail tracks its slot

    def __post_init__(self):
        for name in ("lookahead", "min_step", "keep_s", "max_offset", "loop_cut", "loop_arc"):
            if not getattr(self, name) > 0:
                raise ValueError(f"passage.{name}: must be > 0, got {getattr(self, name)}")
        for name in ("gap_gain", "catch_up"):
            if getattr(self, name) < 0:
                raise ValueError(f"passage.{name}: must be >= 0, got {getattr(self, name)}")


class Trail:
    """The positions one robot was heard at, as a polyline with its arc length, loops cut.

    A robot held up in front of obstacles goes back and forth or round in a circle before
    it finds its way; its followers need the way, not the search. When a new position
    comes within ``loop_cut`` m of a point more than ``loop_arc`` m back along the trail,
    the part in between is dropped: the short chord joins two points the robot stood on.
    """

    def __init__(self, min_step: float = 0.1, loop_cut: float = 0.5, loop_arc: float = 2.0):
        self.min_step, self.loop_cut, self.loop_arc = min_step, loop_cut, loop_arc
        self.points: list[tuple[float, float, float, float]] = []  # t, x, y, s
        self.cuts = 0  # loops cut so far: a follower's projection starts again after a cut

    def add(self, t: float, x: float, y: float) -> None:
        """Append a heard position if it is newer and ``min_step`` from the last point."""
        pts = self.points
        if not pts:
            pts.append((t, x, y, 0.0))
            return
        t0, x0, y0, s0 = pts[-1]
        if t <= t0:
            return
        d = math.hypot(x - x0, y - y0)
        if d < self.min_step:
            return
        s_new, cut2 = s0 + d, self.loop_cut * self.loop_cut
        for k, (_, xk, yk, sk) in enumerate(pts):
            if sk > s_new - self.loop_arc:
                break
            if (x - xk) ** 2 + (y - yk) ** 2 < cut2:  # the earliest: the largest loop
                del pts[k + 1 :]
                self.cuts += 1
                pts.append((t, x, y, sk + math.hypot(x - xk, y - yk)))
                return
        pts.append((t, x, y, s_new))

    def prune(self, t_min: float) -> None:
        """Drop points older than ``t_min`` (keeps at least the newest two)."""
        pts = self.points
        k = 0
        while k < len(pts) - 2 and pts[k][0] < t_min:
            k += 1
        if k:
            del pts[:k]

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class TrailReference:
    """Where a follower aims this protocol tick, and how fast it goes there."""

    aim: tuple[float, float]  # P_aim: the reference u2 tracks
    speed: float  # v_trail (m/s), along the direction to P_aim
    gap: float  # m of arc length behind the point one spacing behind the predecessor
    offset: float  # m from the robot to the trail


def project(path: list[tuple[float, float, float]], x: float, y: float, s_min: float):
    """(distance, arc length) of the point of ``path`` [(x, y, s), ...] nearest to (x, y),
    among the segments that end at arc length >= ``s_min`` (the projection never jumps back
    to an earlier loop of the trail)."""
    best = (math.inf, path[-1][2])
    for (ax, ay, sa), (bx, by, sb) in zip(path, path[1:]):
        if sb < s_min:
            continue
        dx, dy = bx - ax, by - ay
        L2 = dx * dx + dy * dy
        u = 0.0 if L2 <= 0 else min(max(((x - ax) * dx + (y - ay) * dy) / L2, 0.0), 1.0)
        d = math.hypot(ax + u * dx - x, ay + u * dy - y)
        if d < best[0]:
            best = (d, sa + u * (sb - sa))
    return best


def point_at(path: list[tuple[float, float, float]], s: float) -> tuple[float, float]:
    """The point of ``path`` at arc length ``s`` (clipped to its ends)."""
    if s <= path[0][2]:
        return path[0][0], path[0][1]
    for (ax, ay, sa), (bx, by, sb) in zip(path, path[1:]):
        if s <= sb:
            u = 0.0 if sb <= sa else (s - sa) / (sb - sa)
            return ax + u * (bx - ax), ay + u * (by - ay)
    return path[-1][0], path[-1][1]


class TrailFollower:
    """One agent's trails of the robots it hears of, and its reference on its predecessor's."""

    def __init__(self, params: PassageParams = PassageParams()):
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.trails: dict[int, Trail] = {}
        # The robot's last projection on each trail: (arc length, the trail's cuts then).
        self._s: dict[int, tuple[float, int]] = {}
        self.following: int | None = None  # the predecessor it followed at the last tick

    def hear(self, t: float, records: dict) -> None:
        """Add the newest heard positions: ``records`` {id: (t_j, (x, y), velocity, fallen)},
        as RobotAgent.records gives them."""
        pp = self.params
        keep = t - pp.keep_s
        for j, (t_j, (x, y), _, fallen) in records.items():
            if fallen:
                continue
            trail = self.trails.get(j)
            if trail is None:
                trail = self.trails[j] = Trail(pp.min_step, pp.loop_cut, pp.loop_arc)
            trail.add(t_j, x, y)
            trail.prune(keep)

    def reference(
        self,
        position: tuple[float, float],
        predecessor: int,
        pred_position: tuple[float, float],
        pred_velocity: tuple[float, float],
        spacing: float,
    ) -> TrailReference | None:
        """The follower's reference on the trail of ``predecessor``, now at ``pred_position``
        (extrapolated to now) moving at ``pred_velocity``; None (track the slot) if there is
        no trail yet or the robot is farther than ``max_offset`` from it."""
        pp = self.params
        trail = self.trails.get(predecessor)
        if trail is None or len(trail) < 2:
            self.following = None
            return None
        path = [(x, y, s) for _, x, y, s in trail.points]
        lx, ly, ls = path[-1]
        path.append((pred_position[0], pred_position[1],
                     ls + math.hypot(pred_position[0] - lx, pred_position[1] - ly)))  # fmt: skip
        s_end = path[-1][2]
        x, y = position
        last = self._s.get(predecessor)
        s_last = -math.inf
        if last is not None and self.following == predecessor and last[1] == trail.cuts:
            s_last = last[0]
        offset, s_self = project(path, x, y, s_last - pp.lookahead)
        if offset > pp.max_offset:
            self.following = None
            return None
        self._s[predecessor] = (s_self, trail.cuts)
        self.following = predecessor
        # Behind the point one spacing back along the trail, and never closer than a spacing
        # in a straight line (a trail that loops brings the predecessor back near it).
        direct = math.hypot(pred_position[0] - x, pred_position[1] - y)
        gap = min((s_end - spacing) - s_self, direct - spacing)
        aim = point_at(path, min(s_self + pp.lookahead, s_end))
        v_pred = math.hypot(pred_velocity[0], pred_velocity[1])
        speed = min(max(v_pred + pp.gap_gain * gap, 0.0), v_pred + pp.catch_up)
        return TrailReference(aim, speed, gap, offset)


def predecessor(assignment: dict[int, int], me: int) -> int | None:
    """The robot on the line point in front of ``me``'s (point k - 1), None at the head."""
    k = assignment.get(me, -1)
    if k <= 0:
        return None
    for j, point in assignment.items():
        if point == k - 1:
            return j
    return None
