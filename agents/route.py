"""A local route on a grid: the navigator's way out of a pocket it cannot see out of.

The navigator's gap search (agents/navigation.py) looks along straight rays; in a staggered
field a robot between three discs sees every ray meet a disc (the exits are curved paths
round the nearest one), and aims at the one direction left, often into a teammate in the
next gap. While a detour is stalled or boxed in, :func:`grid_route` finds a shortest path
over what the robot knows (remembered obstacles and walls, the teammates it senses or
hears), on a square grid round it, to the cell that best trades path length for the
straight-line distance left to the slot (the slot may lie beyond the grid, or in an
obstacle). Dijkstra on the 8-connected grid of free cells (scipy.sparse.csgraph).
"""

from __future__ import annotations

import math

import numpy as np

from agents.directions import wall_chain
from agents.safety import FALLEN_ROBOT, OBSTACLE, ROBOT, Obj

# The four neighbour offsets that, with their opposites (an undirected graph), make the
# 8-connected grid, and their lengths in cells.
_STEPS = ((1, 0, 1.0), (0, 1, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0)))


def free_cells(
    origin: tuple[float, float], n: int, cell: float, centres: np.ndarray, radii: np.ndarray
) -> np.ndarray:
    """(n, n) mask of the grid cells (index [i, j] at origin + (i, j) cell) whose centre lies
    outside every disc (``centres`` (k, 2), ``radii`` (k,), already inflated)."""
    axis = np.arange(n) * cell
    xs, ys = origin[0] + axis, origin[1] + axis
    free = np.ones((n, n), bool)
    for (cx, cy), r in zip(centres, radii):
        # Only the cells of the disc's bounding box: a few hundred, not n^2.
        i0, i1 = np.searchsorted(xs, (cx - r, cx + r))
        j0, j1 = np.searchsorted(ys, (cy - r, cy + r))
        if i0 >= i1 or j0 >= j1:
            continue
        dx = (xs[i0:i1] - cx)[:, None]
        dy = (ys[j0:j1] - cy)[None, :]
        free[i0:i1, j0:j1] &= dx * dx + dy * dy > r * r
    return free


def grid_side(half_width: float, cell: float) -> int:
    """Cells along a side of the grid of :func:`grid_route` (odd: the robot in the middle)."""
    return 2 * int(round(half_width / cell)) + 1


def grid_route(
    p: tuple[float, float],
    goal: tuple[float, float],
    centres: np.ndarray,
    radii: np.ndarray,
    half_width: float = 6.0,
    cell: float = 0.1,
    goal_radius: float = 0.5,
) -> np.ndarray | None:
    """The shortest path from ``p`` through the free cells of a square grid of side
    2 ``half_width`` centred on ``p`` (discs ``centres``, ``radii``, inflated by the robot's
    own radius and clearance), to the cell c on the grid's edge or within ``goal_radius`` of
    ``goal`` that minimises path(c) + |c - goal|.

    Returns the path's points from ``p`` on ((m, 2), m >= 2), or None when no cell but the
    start is reachable or the start itself is the best (nothing to gain). The start cell is
    always free: a robot that its filter holds at the margin sits on the inflated boundary.
    """
    # Imported here: only a robot boxed in plans, and an agent process starts without it.
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    n = grid_side(half_width, cell)
    c0 = n // 2
    origin = (p[0] - c0 * cell, p[1] - c0 * cell)
    free = free_cells(origin, n, cell, centres, radii)
    free[c0, c0] = True
    index = np.arange(n * n).reshape(n, n)
    rows, cols, lengths = [], [], []
    for di, dj, length in _STEPS:  # di >= 0: pairs (i, j), (i + di, j + dj) both on the grid
        a = np.s_[0 : n - di, max(0, -dj) : n - max(0, dj)]
        b = np.s_[di:n, max(0, dj) : n - max(0, -dj)]
        both = free[a] & free[b]
        if di and dj:  # a diagonal step only past two free cells: no corner is cut
            both &= free[di:n, max(0, -dj) : n - max(0, dj)]  # (i + di, j)
            both &= free[0 : n - di, max(0, dj) : n - max(0, -dj)]  # (i, j + dj)
        rows.append(index[a][both])
        cols.append(index[b][both])
        lengths.append(np.full(int(both.sum()), length * cell))
    edges = (np.concatenate(lengths), (np.concatenate(rows), np.concatenate(cols)))
    graph = coo_matrix(edges, shape=(n * n, n * n)).tocsr()
    start = int(index[c0, c0])
    dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
    axis = np.arange(n) * cell
    gx = origin[0] + axis - goal[0]
    gy = origin[1] + axis - goal[1]
    left = np.hypot(gx[:, None], gy[None, :])
    # Where a route may end: on the grid's edge (the slot beyond it) or near the slot. Any
    # cell would do for the score, but then the start would always tie for the best.
    end = left <= goal_radius
    end[0, :] = end[-1, :] = end[:, 0] = end[:, -1] = True
    score = np.where(end.ravel() & np.isfinite(dist), dist + left.ravel(), np.inf)
    best = int(np.argmin(score))
    if best == start or not np.isfinite(score[best]):
        return None
    path = [best]
    while path[-1] != start:
        path.append(int(pred[path[-1]]))
    path.reverse()
    ij = np.array(path)
    return np.column_stack([origin[0] + (ij // n) * cell, origin[1] + (ij % n) * cell])


def route_obstacles(
    centres: np.ndarray, rho: np.ndarray, objs: list[Obj], r_self: float, clearance: float,
    predict_s: float, here,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """What a route avoids: the navigator's known discs (``centres``, ``rho``: inflated by
    the robot's radius and the whole ``clearance``), the path a moving obstacle sweeps over
    ``predict_s`` (a chain of discs, :func:`agents.directions.wall_chain`, as in the gap
    search: its two ends alone leave a gap once it moves more than its diameter), and the
    robots sensed or heard (rows of ``objs``), all inflated by the robot's radius and half
    the clearance: the filter holds a robot at the full one, so a robot it holds starts
    outside them. A swept path's discs that hold the robot (``here``: an obstacle coming at
    it) are left out: the route has to leave that path, not start sealed in it."""
    grow = r_self + 0.5 * clearance
    extra_c, extra_r, swept, swept_r = [], [], [], []
    for cx, cy, r, vx, vy, kind, _, _ in objs:
        if kind == ROBOT:
            extra_c.append((cx, cy))
            extra_r.append(r + grow)
        elif kind in (OBSTACLE, FALLEN_ROBOT) and math.hypot(vx, vy) >= 1e-3:
            swept.append((cx, cy, cx + predict_s * vx, cy + predict_s * vy))
            swept_r.append(r + grow)
    if swept:
        c, r_chain, _ = wall_chain(np.array(swept), np.array(swept_r))
        outside = np.hypot(c[:, 0] - here[0], c[:, 1] - here[1]) > r_chain
        extra_c += c[outside].tolist()
        extra_r += r_chain[outside].tolist()
    rho = rho - 0.5 * clearance
    if extra_c:
        return np.vstack([centres, np.array(extra_c)]), np.concatenate([rho, np.array(extra_r)])
    return centres, rho


def route_direction(path: np.ndarray, lookahead: float, here=None) -> float:
    """The direction (rad) from ``here`` (default: the path's start) to the path's point
    ``lookahead`` m along it (its end if shorter): pure pursuit, so a robot beside its path
    is steered back onto it."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    along = np.cumsum(seg)
    k = int(np.searchsorted(along, lookahead))
    k = min(k + 1, len(path) - 1)
    d = path[k] - (path[0] if here is None else here)
    return math.atan2(float(d[1]), float(d[0]))


class RouteFollower:
    """A route out of a stall or a pocket, kept between protocol ticks (one per robot).

    A route is started by a trigger (the navigator's: stalled, or boxed in), planned once
    and followed (pure pursuit: towards its point 2 ``r_self`` along) to its end, for
    ``hold_s`` at most. It is planned anew only when something now blocks the rest of it
    (beyond one cell from the robot) or the robot is more than 2 cells + 0.2 m off it:
    re-planned every tick, a route round one obstacle flips between its two nearly equal
    sides (measured: a robot in front of a head-on disc turned back and forth,
    docs/safety.md "Round 6").
    """

    def __init__(self, r_self: float, hold_s: float, half_width: float, cell: float):
        self.r_self, self.hold_s, self.half_width, self.cell = r_self, hold_s, half_width, cell
        self.until = -math.inf  # following a route until then (s)
        self.path: np.ndarray | None = None  # its points from the robot on

    def step(
        self,
        t: float,
        p,
        goal,
        centres: np.ndarray,
        rho: np.ndarray,
        trigger: bool,
    ) -> float | None:
        """The direction (rad) to follow at ``t`` from ``p``, or None (no route, or it
        ended); ``centres``, ``rho``: what to avoid (:func:`route_obstacles`)."""
        if trigger and t >= self.until:
            self.until, self.path = t + self.hold_s, None
        if t >= self.until:
            self.stop()
            return None
        here = np.array([float(p[0]), float(p[1])])
        path = self.path
        if path is not None:
            off = np.hypot(*(path - here).T)
            k = int(np.argmin(off))
            path = path[k:]
            ahead = path[np.hypot(*(path - here).T) > self.cell]
            if off[k] > 2 * self.cell + 0.2 or _meets(ahead, centres, rho):
                path = None
        if path is None:
            path = grid_route((float(p[0]), float(p[1])), goal, centres, rho, self.half_width,
                              self.cell)  # fmt: skip
            if path is None:
                self.stop()
                return None
        self.path = path
        if len(path) < 2 or float(np.hypot(*(path[-1] - here))) < 2 * self.r_self:  # its end
            self.stop()
            return None
        return route_direction(path, 2 * self.r_self, here)

    def stop(self) -> None:
        self.until, self.path = -math.inf, None


def _meets(points: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> bool:
    """Whether any of ``points`` lies inside a disc."""
    if not len(centres) or not len(points):
        return False
    d = np.hypot(points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1])
    return bool((d < radii[None, :]).any())
