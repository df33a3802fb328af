"""Planar geometry that a robot's brain and the world share: discs, walls, moving objects.

* A **disc** (a circular obstacle, or a robot) is a row ``[x, y, r]``.
* A **wall** is a line segment ``[x1, y1, x2, y2]`` with a ``thickness``: the wall is
  every point within ``thickness / 2`` of the segment (a capsule; thickness 0 is a
  line). A wall therefore behaves exactly like a disc of radius ``thickness / 2``
  centred on the segment's point closest to the robot, which is how the avoidance
  term u3 (eq. 7-8, one centre and one radius per object) and the detection rows see
  it: :func:`wall_detection_rows`.
* A **moving obstacle** follows a :class:`model.trajectory.Motion`: a constant velocity,
  or a polyline of waypoints with a speed per leg (the same class drives the target).

Distances are signed: positive outside, negative inside (overlap). Normals are unit
vectors pointing from the object towards the point, the direction that increases the
distance. Everything is vectorised: ``points`` is ``(n, 2)``, the objects ``(k, 3)``
or ``(m, 4)``, and results are ``(n, k)`` or ``(n, m)`` (``(..., 2)`` for vectors).
Plain numpy: no scipy, so a robot process can import this cheaply.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from model.segments import point_segment_distance, segment_distance
from model.trajectory import GeometryError, Motion

# point_segment_distance, segment_distance: model.segments (typed, compiled), re-exported
__all__ = [
    "GeometryError", "Motion", "Obstacles", "WALL", "point_segment_distance", "segment_distance",
]  # fmt: skip

# Detection kinds (bus.messages.SensorReading rows: kind, id, x, y, radius; bus.messages.Detected
# has the same numbers, tests/test_geometry.py checks it): 0 obstacle, 1 robot, 2 fallen robot,
# 3 robot without a brain; a wall is reported as its closest point.
WALL = 4

_EMPTY2 = np.zeros((0, 2))


# -- input checks --------------------------------------------------------------------------
def as_discs(discs, what: str = "obstacles") -> np.ndarray:
    """``discs`` as a float ``(k, 3)`` array [x, y, r], r >= 0, or a one-line error."""
    a = np.asarray(discs, dtype=float)
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3:
        raise GeometryError(f"{what}: need rows [x, y, radius], got shape {a.shape}")
    if not np.isfinite(a).all():
        raise GeometryError(f"{what}: values must be finite")
    if (a[:, 2] < 0).any():
        raise GeometryError(f"{what}: radius must be >= 0, got {a[:, 2].min()}")
    return a


def as_walls(walls, thickness=0.0, what: str = "walls") -> tuple[np.ndarray, np.ndarray]:
    """``walls`` as ``(m, 4)`` [x1, y1, x2, y2] and their thicknesses ``(m,)``.

    ``thickness`` is one value for all walls or one per wall; a fifth column in
    ``walls`` overrides it.
    """
    a = np.asarray(walls, dtype=float)
    if a.size == 0:
        return np.zeros((0, 4)), np.zeros(0)
    if a.ndim != 2 or a.shape[1] not in (4, 5):
        raise GeometryError(f"{what}: need rows [x1, y1, x2, y2(, thickness)], got shape {a.shape}")
    if not np.isfinite(a).all():
        raise GeometryError(f"{what}: values must be finite")
    if a.shape[1] == 5:
        th = a[:, 4].copy()
        a = a[:, :4]
    else:
        th = np.broadcast_to(np.asarray(thickness, dtype=float), (len(a),)).copy()
    if (th < 0).any():
        raise GeometryError(f"{what}: thickness must be >= 0, got {th.min()}")
    return np.ascontiguousarray(a), th


# -- discs -----------------------------------------------------------------------------------
def disc_distances(points: np.ndarray, discs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance from each point to each disc's surface, and the outward normals.

    Returns ``(dist (n, k), normal (n, k, 2))`` with dist = |p - c| - r. At the centre
    itself the normal is +x (any direction is as good; this one is deterministic).
    """
    points = np.atleast_2d(points)
    delta = points[:, None, :] - discs[None, :, :2]
    centre_dist = np.hypot(delta[..., 0], delta[..., 1])
    safe = np.where(centre_dist > 1e-12, centre_dist, 1.0)
    normal = delta / safe[..., None]
    normal[centre_dist <= 1e-12] = (1.0, 0.0)
    return centre_dist - discs[None, :, 2], normal


# -- segments ----------------------------------------------------------------------------------
def closest_on_segments(points: np.ndarray, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point of each segment closest to each point, and its parameter t in [0, 1].

    Returns ``(closest (n, m, 2), t (n, m))``; q = a + t (b - a). A zero-length
    segment is its end point.
    """
    points = np.atleast_2d(points)
    a = segments[:, :2]
    ab = segments[:, 2:] - a
    len2 = (ab * ab).sum(axis=1)
    ap = points[:, None, :] - a[None, :, :]
    t = (ap * ab[None]).sum(axis=2) / np.where(len2 > 0, len2, 1.0)[None]
    t = np.clip(t, 0.0, 1.0)
    return a[None] + t[..., None] * ab[None], t


def wall_distances(
    points: np.ndarray, walls: np.ndarray, thickness: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance from each point to each wall's surface, normals and closest points.

    Returns ``(dist (n, m), normal (n, m, 2), closest (n, m, 2))``: dist = |p - q| -
    thickness / 2 with q the closest point of the segment (the capsule's distance
    function). On the segment itself the normal is the segment's left normal.
    """
    points = np.atleast_2d(points)
    q, _ = closest_on_segments(points, walls)
    delta = points[:, None, :] - q
    d = np.hypot(delta[..., 0], delta[..., 1])
    on = d <= 1e-12
    normal = delta / np.where(on, 1.0, d)[..., None]
    if on.any():
        normal[on] = np.broadcast_to(_left_normals(walls)[None], normal.shape)[on]
    return d - 0.5 * thickness[None, :], normal, q


def _left_normals(walls: np.ndarray) -> np.ndarray:
    ab = walls[:, 2:] - walls[:, :2]
    n = np.stack([-ab[:, 1], ab[:, 0]], axis=1)
    length = np.hypot(n[:, 0], n[:, 1])
    n[length > 0] /= length[length > 0, None]
    n[length == 0] = (1.0, 0.0)
    return n


def wall_as_discs(
    point: np.ndarray, walls: np.ndarray, thickness: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each wall seen from ``point`` as a disc: centre = closest point of the segment,
    radius = thickness / 2 (0 for a thin wall), and the distance to its surface.

    This is how u3 (eq. 7-8) and the safety filter, which need one centre and one
    radius per object, treat a wall: locally the capsule and that disc share the
    distance and its gradient, so the push is along the wall's normal.
    Returns ``(discs (m, 3), dist (m,))``.
    """
    dist, _, q = wall_distances(np.asarray(point, float)[None], walls, thickness)
    return np.column_stack([q[0], 0.5 * thickness]), dist[0]


# -- detection -------------------------------------------------------------------------------
def wall_detection_rows(
    point: np.ndarray,
    detection_radius: float,
    walls: np.ndarray,
    thickness: np.ndarray,
    kind: int = WALL,
) -> np.ndarray:
    """The walls a robot at ``point`` detects, as SensorReading rows [kind, id, x, y, r].

    A wall is detected when its surface is within ``detection_radius`` of the robot's
    centre: the same rule as a disc obstacle (centre within R + r_ob, eq. 7). The row's
    centre is the wall's closest point and r its half thickness (see
    :func:`wall_as_discs`).
    """
    if len(walls) == 0:
        return np.zeros((0, 5))
    discs, dist = wall_as_discs(point, walls, thickness)
    seen = np.flatnonzero(dist <= detection_radius)
    out = np.empty((len(seen), 5))
    out[:, 0] = kind
    out[:, 1] = seen
    out[:, 2:] = discs[seen]
    return out


def detect(
    points: np.ndarray,
    detection_radii: np.ndarray,
    discs: np.ndarray,
    walls: np.ndarray | None = None,
    thickness: np.ndarray | None = None,
    disc_kind: int = 0,
) -> list[np.ndarray]:
    """Per robot, the discs and walls whose surface is within its detection radius.

    Rows [kind, id, x, y, r] (discs first, then walls as in
    :func:`wall_detection_rows`); the world adds the robots itself.
    """
    points = np.atleast_2d(np.asarray(points, dtype=float))
    R = np.broadcast_to(np.asarray(detection_radii, dtype=float), (len(points),))
    d_disc, _ = disc_distances(points, discs) if len(discs) else (np.zeros((len(points), 0)), None)
    if walls is not None and thickness is None:
        thickness = np.zeros(len(walls))  # walls without a thickness: bare segments
    out = []
    for i, p in enumerate(points):
        seen = np.flatnonzero(d_disc[i] <= R[i])
        rows = np.empty((len(seen), 5))
        rows[:, 0] = disc_kind
        rows[:, 1] = seen
        rows[:, 2:] = discs[seen]
        if walls is not None and thickness is not None and len(walls):
            rows = np.vstack([rows, wall_detection_rows(p, R[i], walls, thickness)])
        out.append(rows)
    return out


# -- moving objects (model.trajectory.Motion) ------------------------------------------------
@dataclass(frozen=True)
class Obstacles:
    """Disc obstacles, some of them moving: their discs and velocities at any time.

    ``radii (k,)`` and one :class:`Motion` per obstacle (``Motion.still`` for a fixed one).
    """

    radii: np.ndarray
    motions: tuple[Motion, ...]

    @staticmethod
    def fixed(discs) -> Obstacles:
        d = as_discs(discs)
        return Obstacles(d[:, 2].copy(), tuple(Motion.still(c) for c in d[:, :2]))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Discs ``(k, 3)`` [x, y, r] and velocities ``(k, 2)`` at time t (do not modify)."""
        if not self.moving.any():
            return self._fixed
        k = len(self.radii)
        discs, vel = np.empty((k, 3)), np.empty((k, 2))
        for i, m in enumerate(self.motions):
            discs[i, :2], vel[i] = m.state(t)
        discs[:, 2] = self.radii
        return discs, vel

    @cached_property
    def _fixed(self) -> tuple[np.ndarray, np.ndarray]:
        discs = np.column_stack(
            [np.array([m.start for m in self.motions]).reshape(-1, 2), self.radii]
        )
        return discs, np.zeros((len(self.radii), 2))

    @cached_property
    def moving(self) -> np.ndarray:
        """(k,) bool: which obstacles ever move."""
        return np.array([m.moving for m in self.motions], dtype=bool)


def capsule_outline(
    x1: float, y1: float, x2: float, y2: float, r: float, n: int = 16
) -> np.ndarray:
    """The outline (k, 2) of every point within ``r`` of the segment (a wall's shape)."""
    a = np.arctan2(y2 - y1, x2 - x1)
    cap = np.linspace(-np.pi / 2, np.pi / 2, n)
    end = np.column_stack([x2 + r * np.cos(a + cap), y2 + r * np.sin(a + cap)])
    start = np.column_stack([x1 + r * np.cos(a + np.pi + cap), y1 + r * np.sin(a + np.pi + cap)])
    return np.vstack([end, start])


def unit(v: np.ndarray) -> np.ndarray:
    """v / |v| along the last axis (zero vectors stay zero)."""
    n = np.sqrt((v * v).sum(axis=-1, keepdims=True))
    return np.divide(v, n, out=np.zeros_like(v, dtype=float), where=n > 0)


def clip_segments_to_disc(
    segments: np.ndarray, centre: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """The part of each segment inside the disc (centre, radius), and which ones have any.

    Returns ``(clipped (m, 4), inside (m,) bool)``; rows not inside are left as they were.
    """
    a = segments[:, :2] - centre
    ab = segments[:, 2:] - segments[:, :2]
    A = (ab * ab).sum(axis=1)
    B = 2 * (a * ab).sum(axis=1)
    C = (a * a).sum(axis=1) - radius * radius
    disc = B * B - 4 * A * C
    safe_A = np.where(A > 0, A, 1.0)
    root = np.sqrt(np.maximum(disc, 0.0))
    t0 = np.clip((-B - root) / (2 * safe_A), 0.0, 1.0)
    t1 = np.clip((-B + root) / (2 * safe_A), 0.0, 1.0)
    point_inside = C <= 0  # zero-length segments: inside if their point is
    inside = np.where(A > 0, (disc >= 0) & (t1 > t0), point_inside)
    out = segments.copy()
    p0 = segments[:, :2] + t0[:, None] * ab
    p1 = segments[:, :2] + t1[:, None] * ab
    out[inside & (A > 0)] = np.column_stack([p0, p1])[inside & (A > 0)]
    return out, inside


def visible_walls(
    point: np.ndarray, detection_radius: float, walls: np.ndarray, thickness: np.ndarray
) -> np.ndarray:
    """The parts of the walls a robot at ``point`` senses, rows [id, x1, y1, x2, y2, thickness].

    Each wall's centre line clipped to the disc of radius ``detection_radius +
    thickness / 2`` (the wall's surface within the detection radius, as in
    :func:`wall_detection_rows`): what a range sensor shows of it, for a gap search.
    """
    if len(walls) == 0:
        return np.zeros((0, 6))
    out = []
    for k, (seg, th) in enumerate(zip(walls, thickness)):
        clipped, inside = clip_segments_to_disc(
            seg[None], np.asarray(point, float), detection_radius + 0.5 * th
        )
        if inside[0]:
            out.append([k, *clipped[0], th])
    return np.array(out, dtype=float).reshape(-1, 6)
