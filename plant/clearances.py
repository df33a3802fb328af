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
        moving = {k for k, _ in sur.moving_obstacles}
        self.cols = sur.q + sur.m
        self._moving = sorted(moving)
        self._still = [k for k in range(self.cols) if k not in moving]
        # Per robot: where its row of still objects was computed, and that row as
        # (clearance, column) in ascending order (the broad phase reads the nearest first).
        self._at: list[tuple[float, float]] = [(math.inf, math.inf)] * n
        self._near: list[list[tuple[float, int]]] = [[] for _ in range(n)]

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
        still = self._still
        for i in range(n):
            row = c_obs[i]
            self._at[i] = pos[i]
            self._near[i] = sorted([(row[k], k) for k in still])
        return c_obs, c_rob

    def minima(self, rows: list[list[float]]) -> tuple[float, float]:
        """min(map(min, c_obs)) and min(map(min, c_rob)) of :meth:`full` at the positions of
        ``rows`` (the states, x and y first), from the pairs that can reach the minimum."""
        return self._min_objects(rows), self._min_robots(rows)

    def _min_robots(self, rows: list[list[float]]) -> float:
        # The upper triangle in row-major order: the order of first occurrences in c_rob.
        r, hypot = self.r, math.hypot
        n = len(rows)
        lo = math.inf
        for i in range(n - 1):
            si = rows[i]
            xi, yi = si[0], si[1]
            ri = r[i]
            for j in range(i + 1, n):
                sj = rows[j]
                c = hypot(xi - sj[0], yi - sj[1]) - ri - r[j]
                if c < lo:
                    lo = c
        return lo

    def _min_objects(self, rows: list[list[float]]) -> float:
        if not self.cols:
            return math.inf
        hypot, r, near = math.hypot, self.r, self._near
        moving = self._moving
        at = self._at
        moved = []
        # An upper bound of the minimum: a still object's clearance now is within the robot's
        # displacement of its clearance then; a moving one's is computed.
        upper = math.inf
        now: dict[tuple[int, int], float] = {}
        for i, s in enumerate(rows):
            x, y = s[0], s[1]
            ax, ay = at[i]
            d = hypot(x - ax, y - ay)
            if not d <= _REFRESH:  # far, or never computed (inf, nan)
                self._refresh(i, x, y)
                d = 0.0
            moved.append(d)
            row = near[i]
            if row:
                bound = row[0][0] + d + _SLACK
                if bound < upper:
                    upper = bound
            for k in moving:
                c = now[i, k] = self._exact(i, k, x, y)
                if c < upper:
                    upper = c
        # Every pair that can be at or below the upper bound, in row-major order.
        lo = math.inf
        for i, s in enumerate(rows):
            reach = upper + moved[i] + _SLACK
            cols = []
            for c, k in near[i]:
                if c > reach:
                    break
                cols.append(k)
            if moving:
                cols = sorted(cols + moving)
            elif len(cols) > 1:
                cols.sort()
            for k in cols:
                c = now.get((i, k))
                if c is None:
                    c = self._exact(i, k, s[0], s[1])
                if c < lo:
                    lo = c
        return lo

    def _refresh(self, i: int, x: float, y: float) -> None:
        row = self.sur.clearances_scalar([(x, y)], [self.r[i]])[0]
        self._at[i] = (x, y)
        self._near[i] = sorted([(row[k], k) for k in self._still])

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
