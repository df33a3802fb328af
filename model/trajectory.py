"""A point that moves: at a constant velocity, or along waypoints with a speed per leg.

One class, :class:`Motion`, drives the virtual target along ``target.waypoints``
(agents/target.py ``TargetPath``) and moving obstacles in the world (plant/world.py),
so the brain and the world read the same path the same way.

* **Constant velocity**: position(t) = start + velocity (t - t0).
* **Waypoints** ``(w, 2)`` (the first is the start) with one speed per leg: the point
  drives each leg at its speed. After the last waypoint it ``then`` does "stop" (stays
  there), "continue" (goes on along the last leg at its speed), "loop" (drives back to
  the first waypoint at the first leg's speed and starts again) or "reverse" (drives the
  polyline back and forth).
* **Rounded corners** (``corner_radius`` > 0): every corner between two legs becomes a
  circular arc of that radius tangent to both legs, so the path is smooth (C1: the
  heading turns at speed / radius instead of jumping). The arc is split at its middle
  between the two legs' speeds. Not rounded: a U-turn (nothing to round) and the joint
  where a loop closes (the first pass starts exactly at the first waypoint). A radius
  that does not fit a corner (the arcs' tangent lengths exceed a leg) is refused with
  one line naming the corner.

Before ``t0`` the point stands at its start. Everything is evaluated on Python floats
(:meth:`Motion.at`): it runs every protocol tick in every agent and every tick in the
world, where numpy's per-call cost would dominate.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

THEN = ("stop", "continue", "loop", "reverse")
LINE, ARC = 0, 1
_U_TURN = math.pi - 1e-6  # rad: a corner this sharp is a U-turn, left sharp


class GeometryError(ValueError):
    """An obstacle, wall or path given in a shape or with values that cannot be used."""


Pose = tuple[float, float, float, float, float, float]  # x, y, vx, vy, heading, turn rate


@dataclass(frozen=True)
class Motion:
    """How a point moves (see the module docstring); build with :meth:`still`,
    :meth:`constant` or :meth:`along`."""

    start: np.ndarray
    velocity: np.ndarray | None = None
    waypoints: np.ndarray | None = None
    speeds: np.ndarray | None = None
    then: str = "stop"
    t0: float = 0.0
    corner_radius: float = 0.0

    # -- construction ------------------------------------------------------------------------
    @staticmethod
    def still(point) -> Motion:
        return Motion(_point(point, "start"), velocity=np.zeros(2))

    @staticmethod
    def constant(start, velocity, t0: float = 0.0) -> Motion:
        return Motion(_point(start, "start"), velocity=_point(velocity, "velocity"), t0=float(t0))

    @staticmethod
    def along(
        waypoints, speeds, then: str = "stop", t0: float = 0.0, corner_radius: float = 0.0
    ) -> Motion:
        """A polyline motion; bad waypoints, speeds, ``then`` or radius: a one-line error."""
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2:
            raise GeometryError(f"waypoints: need at least two [x, y] rows, got shape {w.shape}")
        if not np.isfinite(w).all():
            raise GeometryError("waypoints: values must be finite")
        if then not in THEN:
            raise GeometryError(f"waypoints: then must be one of {', '.join(THEN)}, got {then!r}")
        legs = len(w) - 1
        s = np.asarray(speeds, dtype=float)
        if s.ndim == 0:
            s = np.full(legs, float(s))
        if s.shape != (legs,):
            raise GeometryError(f"speeds: need one per leg ({legs}) or one for all, got {s.shape}")
        if not (np.isfinite(s).all() and (s > 0).all()):
            raise GeometryError(f"speeds: must be > 0 m/s, got {s.tolist()}")
        if not (math.isfinite(corner_radius) and corner_radius >= 0):
            raise GeometryError(f"corner radius: must be >= 0 m, got {corner_radius}")
        length = np.hypot(*np.diff(w, axis=0).T)
        if not (length > 0).any():
            raise GeometryError("waypoints: all the same point")
        m = Motion(w[0].copy(), waypoints=w.copy(), speeds=s.copy(), then=then, t0=float(t0),
                   corner_radius=float(corner_radius))  # fmt: skip
        m._pieces  # noqa: B018 - build now: a radius that does not fit fails here, in one line
        return m

    # -- evaluation ---------------------------------------------------------------------------
    def at(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, vx, vy) at time t."""
        return self.pose(t)[:4]

    def pose(self, t: float) -> Pose:
        """(x, y, vx, vy, heading, turn rate) at time t; the heading of a point at rest is
        that of the leg it stands on (the first before it starts, the last after it stops)."""
        tau = t - self.t0
        if self.waypoints is None:
            x0, y0 = self._start
            vx, vy = self._velocity
            if tau < 0:
                return x0, y0, 0.0, 0.0, self._heading0, 0.0
            return x0 + vx * tau, y0 + vy * tau, vx, vy, self._heading0, 0.0
        pieces, starts, period = self._pieces, self._starts, self._period
        if tau < 0:
            x, y, _, _, h, _ = _eval(pieces[0], 0.0)
            return x, y, 0.0, 0.0, h, 0.0
        if tau >= period:
            if self.then == "stop":
                x, y, _, _, h, _ = _eval(pieces[-1], pieces[-1][1])
                return x, y, 0.0, 0.0, h, 0.0
            if self.then == "continue":
                last = pieces[-1]
                return _eval(last, tau - last[0])
            tau %= period
        k = bisect_right(starts, tau) - 1
        piece = pieces[min(max(k, 0), len(pieces) - 1)]
        return _eval(piece, tau - piece[0])

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (2,) and velocity (2,) at time t, as arrays."""
        x, y, vx, vy = self.at(t)
        return np.array([x, y]), np.array([vx, vy])

    @property
    def end_time(self) -> float:
        """When the motion ends (inf for constant velocity, continue, loops and reversals)."""
        if self.waypoints is None or self.then != "stop":
            return math.inf
        return self.t0 + self._period

    @property
    def moving(self) -> bool:
        """Whether the point ever moves."""
        return self.waypoints is not None or any(self._velocity)

    def sample(self, t_end: float, dt: float = 0.1) -> np.ndarray:
        """Positions (k, 2) from 0 to ``t_end`` every ``dt`` s (for drawing its path)."""
        times = np.arange(0.0, max(t_end, 0.0) + 0.5 * dt, dt)
        return np.array([self.at(float(t))[:2] for t in times]).reshape(-1, 2)

    # -- description (JSON) ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        if self.waypoints is None or self.speeds is None:  # along() sets both, or neither
            return {"start": self.start.tolist(), "velocity": self._velocity_list, "t0": self.t0}
        return {
            "waypoints": self.waypoints.tolist(),
            "speeds": self.speeds.tolist(),
            "then": self.then,
            "t0": self.t0,
            "corner_radius": self.corner_radius,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Motion:
        if "waypoints" in d:
            return Motion.along(d["waypoints"], d["speeds"], d.get("then", "stop"),
                                d.get("t0", 0.0), d.get("corner_radius", 0.0))  # fmt: skip
        return Motion.constant(d["start"], d.get("velocity", [0.0, 0.0]), d.get("t0", 0.0))

    # -- the path, built once ---------------------------------------------------------------------
    @cached_property
    def _start(self) -> tuple[float, float]:
        return float(self.start[0]), float(self.start[1])

    @cached_property
    def _velocity(self) -> tuple[float, float]:
        v = self.velocity if self.velocity is not None else (0.0, 0.0)
        return float(v[0]), float(v[1])

    @property
    def _velocity_list(self) -> list[float]:
        return list(self._velocity)

    @cached_property
    def _heading0(self) -> float:
        vx, vy = self._velocity
        return math.atan2(vy, vx) if (vx or vy) else 0.0

    @cached_property
    def _pieces(self) -> tuple[tuple[float, ...], ...]:
        """Pieces (t_start, duration, LINE, x0, y0, vx, vy, heading) and
        (t_start, duration, ARC, cx, cy, radius, angle0, rate): one polyline period."""
        w, s = self._expanded()
        return _build_pieces(w, s, self.corner_radius)

    @cached_property
    def _starts(self) -> list[float]:
        return [p[0] for p in self._pieces]

    @cached_property
    def _period(self) -> float:
        last = self._pieces[-1]
        return last[0] + last[1]

    def _expanded(self) -> tuple[np.ndarray, np.ndarray]:
        """The waypoints of one period (loop: back to the start; reverse: there and back),
        without zero-length legs, and their legs' speeds."""
        w, s = self.waypoints, self.speeds
        if w is None or s is None:
            raise ValueError("a Motion without waypoints has no polyline")
        if self.then == "loop":
            w, s = np.vstack([w, w[:1]]), np.append(s, s[0])
        elif self.then == "reverse":
            w, s = np.vstack([w, w[-2::-1]]), np.concatenate([s, s[::-1]])
        keep = np.hypot(*np.diff(w, axis=0).T) > 0
        return np.vstack([w[:1], w[1:][keep]]), s[keep]


def _point(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise GeometryError(f"{what}: need [x, y] finite, got {np.asarray(v).tolist()}")
    return a


def _eval(piece: tuple[float, ...], tau: float) -> Pose:
    if piece[2] == LINE:
        _, _, _, x0, y0, vx, vy, heading = piece
        return x0 + vx * tau, y0 + vy * tau, vx, vy, heading, 0.0
    _, _, _, cx, cy, r, a0, rate = piece
    a = a0 + rate * tau
    c, s = math.cos(a), math.sin(a)
    vx, vy = -r * rate * s, r * rate * c
    heading = a + (math.pi / 2 if rate > 0 else -math.pi / 2)
    return cx + r * c, cy + r * s, vx, vy, heading, rate


def _build_pieces(w: np.ndarray, speeds: np.ndarray, radius: float) -> tuple:
    """Lines and corner arcs of the polyline ``w`` (legs at ``speeds``), timed from 0."""
    legs = len(w) - 1
    d = np.diff(w, axis=0)
    length = np.hypot(d[:, 0], d[:, 1]).tolist()
    u = d / np.array(length)[:, None]
    # Tangent length of the arc at each interior corner k (between leg k-1 and leg k).
    cut = [0.0] * (legs + 1)
    turn = [0.0] * (legs + 1)
    if radius > 0:
        for k in range(1, legs):
            cos_t = min(max(float(u[k - 1] @ u[k]), -1.0), 1.0)
            theta = math.acos(cos_t)
            if 1e-9 < theta < _U_TURN:
                turn[k] = theta
                cut[k] = radius * math.tan(theta / 2)
        for k in range(legs):
            if cut[k] + cut[k + 1] > length[k] + 1e-9:
                most = length[k] / (math.tan(turn[k] / 2) + math.tan(turn[k + 1] / 2))
                raise GeometryError(
                    f"corner radius {radius:g} m does not fit leg {k} ({length[k]:.2f} m long "
                    f"between waypoints {k} and {k + 1}): at most {most:.2f} m there"
                )
    pieces: list[tuple[float, ...]] = []
    t = 0.0

    def add_line(a: np.ndarray, b: np.ndarray, speed: float, direction: np.ndarray) -> None:
        nonlocal t
        span = float(np.hypot(*(b - a)))
        if span <= 1e-12:
            return
        vx, vy = float(direction[0]) * speed, float(direction[1]) * speed
        heading = math.atan2(float(direction[1]), float(direction[0]))
        pieces.append((t, span / speed, LINE, float(a[0]), float(a[1]), vx, vy, heading))
        t += span / speed

    def add_arc(k: int) -> None:
        """The arc at corner k in two halves, at leg k-1's then leg k's speed."""
        nonlocal t
        u_in, u_out = u[k - 1], u[k]
        left = u_in[0] * u_out[1] - u_in[1] * u_out[0] > 0
        side = 1.0 if left else -1.0
        start = w[k] - u_in * cut[k]
        normal = side * np.array([-u_in[1], u_in[0]])
        centre = start + radius * normal
        a0 = math.atan2(start[1] - centre[1], start[0] - centre[0])
        half = turn[k] / 2
        for speed, a_from in ((speeds[k - 1], a0), (speeds[k], a0 + side * half)):
            rate = side * float(speed) / radius
            pieces.append((t, half * radius / float(speed), ARC, float(centre[0]),
                           float(centre[1]), radius, a_from, rate))  # fmt: skip
            t += half * radius / float(speed)

    for k in range(legs):
        a = w[k] + u[k] * cut[k]
        b = w[k + 1] - u[k] * cut[k + 1]
        add_line(a, b, float(speeds[k]), u[k])
        if k + 1 < legs and cut[k + 1] > 0:
            add_arc(k + 1)
    return tuple(pieces)
