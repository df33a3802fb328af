"""What the robots share the floor with: disc obstacles (still or moving) and walls.

:class:`Surroundings` keeps where every obstacle is at the world's time, the
clearances robots have to them (one column per obstacle, then one per wall), and
what a robot's range sensor reports of them:

* an obstacle whose centre is within R + r_ob of the robot (eq. 7's detection rule):
  a row ``[OBSTACLE, k, x, y, r_ob]``;
* a wall (a segment with a thickness: a capsule, :mod:`model.geometry`) whose surface is
  within R of the robot: a row ``[WALL, j, x, y, thickness / 2]`` at the segment's point
  closest to the robot (what u3, eq. 7-8, and the safety filter use: one centre and one
  radius per object), and the part of its centre line inside the sensing disc (a row
  ``[j, x1, y1, x2, y2, thickness]``, for the navigator's gap search).

Small teams are served on Python floats (the world's hot path); the arrays are for the
vectorised step of large teams. Moving obstacles follow :class:`model.trajectory.Motion`.
"""

from __future__ import annotations

import math

import numpy as np

from bus.messages import Detected
from model.geometry import as_walls, clip_segments_to_disc


class Surroundings:
    """Obstacles ``(q, 3)`` [x, y, r] (a moving one's row: its radius; where it is comes from
    its motion), their ``motions`` (one per obstacle, None: still; or empty), and walls
    ``(m, 4)`` with their thicknesses ``(m,)``."""

    def __init__(self, obstacles, motions=(), walls=(), thickness=()):
        obs = np.asarray(obstacles, dtype=float).reshape(-1, 3).copy()
        self.q = len(obs)
        motions = tuple(motions) or (None,) * self.q
        if len(motions) != self.q:
            raise ValueError(f"{len(motions)} obstacle motions for {self.q} obstacles")
        self.moving_obstacles = [
            (k, m) for k, m in enumerate(motions) if m is not None and m.moving
        ]
        self.moving = bool(self.moving_obstacles)
        self.radii = obs[:, 2].copy()
        self.walls, self.thickness = as_walls(walls, np.asarray(thickness, dtype=float))
        self.m = len(self.walls)
        # (ax, ay, abx, aby, 1/|ab|^2, half thickness) per wall, for the float paths.
        self.segs = [
            (ax, ay, bx - ax, by - ay, 1.0 / ((bx - ax) ** 2 + (by - ay) ** 2)
             if (bx, by) != (ax, ay) else 0.0, 0.5 * th)
            for (ax, ay, bx, by), th in zip(self.walls.tolist(), self.thickness.tolist())
        ]  # fmt: skip
        self._base = obs
        self.discs = obs.copy()  # (q, 3) where they are now
        self.velocities = np.zeros((self.q, 2))
        self.disc_list = [tuple(row) for row in obs.tolist()]
        self.move_to(0.0)

    def move_to(self, t: float) -> None:
        """Put the moving obstacles where they are at time t."""
        if not self.moving:
            return
        discs = self._base.copy()
        vel = np.zeros((self.q, 2))
        for k, m in self.moving_obstacles:
            x, y, vx, vy = m.at(t)
            discs[k, :2] = x, y
            vel[k] = vx, vy
        self.discs = discs
        self.velocities = vel
        self.disc_list = [tuple(row) for row in discs.tolist()]

    # -- clearances -------------------------------------------------------------------------
    def clearances_scalar(self, pos: list, radii: list) -> list[list[float]]:
        """Per robot, surface-to-surface clearance to every obstacle, then every wall."""
        hypot = math.hypot
        out = []
        for (x, y), r in zip(pos, radii):
            row = [hypot(x - ox, y - oy) - r - orad for ox, oy, orad in self.disc_list]
            for ax, ay, abx, aby, inv, half in self.segs:
                t = ((x - ax) * abx + (y - ay) * aby) * inv
                t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
                row.append(hypot(x - ax - t * abx, y - ay - t * aby) - r - half)
            out.append(row)
        return out

    def clearances(self, pos: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """(n, q + m): the same as :meth:`clearances_scalar`, vectorised."""
        # dx^2 + dy^2 as two planes: the same addition as a sum over a last axis of 2, faster.
        dx = pos[:, 0, None] - self.discs[None, :, 0]
        dy = pos[:, 1, None] - self.discs[None, :, 1]
        c_obs = np.sqrt(dx * dx + dy * dy) - radii[:, None] - self.discs[None, :, 2]
        if not self.m:
            return c_obs
        a = self.walls[:, :2]
        ab = self.walls[:, 2:] - a
        len2 = (ab * ab).sum(axis=1)
        ap = pos[:, None, :] - a[None]
        t = np.clip((ap * ab[None]).sum(axis=2) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
        q = ap - t[..., None] * ab[None]
        c_wall = np.hypot(q[..., 0], q[..., 1]) - radii[:, None] - 0.5 * self.thickness[None]
        return np.concatenate([c_obs, c_wall], axis=1)

    # -- sensing ------------------------------------------------------------------------------
    def detect(self, x: float, y: float, R: float, r: float, row: list[float]) -> list[tuple]:
        """The rows a robot at (x, y) of radius r and detection radius R senses, from its
        clearances ``row`` (obstacles, then walls)."""
        out = []
        for k in range(self.q):
            if row[k] + r <= R:
                ox, oy, orad = self.disc_list[k]
                out.append((Detected.OBSTACLE, k, ox, oy, orad))
        for j, (ax, ay, abx, aby, inv, half) in enumerate(self.segs):
            if row[self.q + j] + r <= R:
                t = ((x - ax) * abx + (y - ay) * aby) * inv
                t = 0.0 if t < 0.0 else 1.0 if t > 1.0 else t
                out.append((Detected.WALL, j, ax + t * abx, ay + t * aby, half))
        return out

    def visible_walls(self, x: float, y: float, R: float, row: list[float], r: float) -> list:
        """Rows [j, x1, y1, x2, y2, thickness] of the wall parts within R of the robot."""
        out = []
        for j in range(self.m):
            if row[self.q + j] + r <= R:
                th = float(self.thickness[j])
                seg, inside = clip_segments_to_disc(
                    self.walls[j : j + 1], np.array([x, y]), R + 0.5 * th
                )
                if inside[0]:
                    out.append((float(j), *seg[0].tolist(), th))
        return out
