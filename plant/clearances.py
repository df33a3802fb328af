"""The clearances of a small team on Python floats, and a broad phase for their minima.

The world needs, after every step, the smallest clearance robot-object and robot-robot
(the contact check, the run's minima, the telemetry), and on a range-sensor tick every
robot's whole row (what it detects). :class:`FloatClearances` computes the whole tables
when they are asked for (:meth:`FloatClearances.full`) and the minima alone otherwise
(:meth:`FloatClearances.minima`), where a robot's clearance to a still obstacle or a wall
cannot have dropped by more than the robot moved since that clearance was computed (the
distance to a disc or a segment is 1-Lipschitz in the robot's position). Only the pairs
that can be as close as the closest one are computed, with the same expression as the
whole table: the minima are the same floats, the first one in row-major order among equal
values as ``min`` over the table gives. Robot-robot pairs are all computed (a few).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from plant.obstacles import Surroundings

# Larger than any rounding of a clearance or a displacement (metres, for coordinates up to
# about 1e6 m): the broad phase computes a pair when its bound is within this of the minimum.
_SLACK = 1e-6
_REFRESH = 0.5  # m: a robot that moved this far since its row was computed gets a new one


class FloatClearances:
    """Clearances of robots of radii ``r`` to ``sur``'s obstacles (then walls) and each other."""

    def __init__(self, sur: Surroundings, r: list[float]) -> None:
        self.sur = sur
        self.r = r
        n = len(r)
        self.cols = sur.q + sur.m
        self._moving = sorted(k for k, _ in sur.moving_obstacles)
        # Robot pairs (i, j > i) in row-major order: the order of first occurrences in c_rob.
        self._pairs = [(i, j, r[i], r[j]) for i in range(n) for j in range(i + 1, n)]
        # Per robot: where its row was computed, that row (a moving obstacle's entry inf: it
        # is computed every time) and its minimum.
        self._at: list[Sequence[float]] = [(math.inf, math.inf)] * n
        self._ref: list[list[float]] = [[] for _ in range(n)]
        self._low = [math.inf] * n

    def full(self, pos: list) -> tuple[list[list[float]], list[list[float]]]:
        """Every clearance: robot-object (n, q + m) and robot-robot (n, n), inf on the
        diagonal; every robot's broad-phase row taken from them."""
        r = self.r
        n = len(pos)
        c_obs = self.sur.clearances_scalar(pos, r)
        c_rob = [[math.inf] * n for _ in range(n)]
        hypot = math.hypot
        for i in range(n):
            xi, yi = pos[i]
            ri, row = r[i], c_rob[i]
            for j in range(i + 1, n):
                xj, yj = pos[j]
                row[j] = c_rob[j][i] = hypot(xi - xj, yi - yj) - ri - r[j]
        for i in range(n):
            self._keep(i, pos[i], c_obs[i])
        return c_obs, c_rob

    def _keep(self, i: int, at: Sequence[float], row: list[float]) -> None:
        if self._moving:
            row = row[:]
            for k in self._moving:
                row[k] = math.inf
        self._at[i], self._ref[i] = at, row
        self._low[i] = min(row) if row else math.inf

    def minima(self, rows: list[list[float]]) -> tuple[float, float]:
        """min(map(min, c_obs)) and min(map(min, c_rob)) of :meth:`full` at the positions of
        ``rows`` (the states, x and y first), from the pairs that can reach the minimum."""
        lo = math.inf
        hypot = math.hypot
        for i, j, ri, rj in self._pairs:
            a, b = rows[i], rows[j]
            c = hypot(a[0] - b[0], a[1] - b[1]) - ri - rj
            if c < lo:
                lo = c
        return (self._min_objects(rows) if self.cols else math.inf), lo

    def _min_objects(self, rows: list[list[float]]) -> float:
        hypot, at, low, moving = math.hypot, self._at, self._low, self._moving
        # An upper bound of the minimum: a still object's clearance now is within the robot's
        # displacement of its clearance then; a moving one's is computed now.
        moved = []
        upper = math.inf
        for i, s in enumerate(rows):
            a = at[i]
            d = hypot(s[0] - a[0], s[1] - a[1])
            if not d <= _REFRESH:  # far, or never computed (inf, nan)
                self._keep(i, (s[0], s[1]), self.sur.clearances_scalar([s[:2]], [self.r[i]])[0])
                d = 0.0
            moved.append(d)
            if low[i] + d < upper:
                upper = low[i] + d
        now: dict[tuple[int, int], float] = {}
        if moving:
            for i, s in enumerate(rows):
                for k in moving:
                    c = now[i, k] = self._exact(i, k, s[0], s[1])
                    if c < upper:
                        upper = c
        # Every pair that can be at or below the upper bound, in row-major order.
        upper += _SLACK
        lo = math.inf
        for i, s in enumerate(rows):
            reach = upper + moved[i] + _SLACK
            if low[i] > reach:
                if not moving:
                    continue
                cols = moving
            else:
                cols = [k for k, c in enumerate(self._ref[i]) if c <= reach]
                if moving:
                    cols = sorted(cols + moving)
            for k in cols:
                c = now[i, k] if (i, k) in now else self._exact(i, k, s[0], s[1])
                if c < lo:
                    lo = c
        return lo

    def _exact(self, i: int, k: int, x: float, y: float) -> float:
        """c_obs[i][k] at (x, y): the expression of Surroundings.clearances_scalar."""
        sur = self.sur
        r = self.r[i]
        if k < sur.q:
            ox, oy, orad = sur.disc_list[k]
            return math.hypot(x - ox, y - oy) - r - orad
        ax, ay, abx, aby, inv, half = sur.segs[k - sur.q]
        t = ((x - ax) * abx + (y - ay) * aby) * inv
        t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
        return math.hypot(x - ax - t * abx, y - ay - t * aby) - r - half
