"""The virtual navigator every robot tracks: a straight line or a path of waypoints (eq. 6)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from model.trajectory import Motion


@dataclass(frozen=True)
class TargetPath:
    """The virtual navigator: c(t) = start + velocity t, or along ``motion``
    (model.trajectory.Motion: waypoints with a speed per leg, rounded corners).

    The formation is held in the frame of the path: its heading is the direction the
    target moves (on a corner arc it turns at the arc's rate, and every slot moves with
    the rotation: the slot's velocity is v_target + omega x d_i)."""

    start: tuple[float, float]
    velocity: tuple[float, float]
    motion: Motion | None = None

    def at(self, t: float) -> tuple[float, float, float, float]:
        """[x, y, vx, vy] at time t."""
        if self.motion is not None:
            return self.motion.at(t)
        vx, vy = self.velocity
        return (self.start[0] + vx * t, self.start[1] + vy * t, vx, vy)

    def frame(self, t: float) -> tuple[float, float]:
        """(heading, turn rate) of the path at time t."""
        if self.motion is None:
            return self.heading, 0.0
        return self.motion.pose(t)[4:]

    @property
    def heading(self) -> float:
        """The heading at the start."""
        if self.motion is not None:
            return self.motion.pose(0.0)[4]
        return math.atan2(self.velocity[1], self.velocity[0])

    @property
    def turns(self) -> bool:
        """Whether the heading ever changes (a path of waypoints)."""
        return self.motion is not None and self.motion.waypoints is not None
