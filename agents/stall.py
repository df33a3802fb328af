"""Stalls: a robot that stopped short of its slot (issue 9's "detect and count stalls").

:class:`StallDetector` is the rule each agent's navigator (agents/navigation.py) applies to
itself and the summary applies to the true trajectories (formation/summary.py): far from
the slot, not closing in, and hardly moving, over a whole window.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol


class StallParams(Protocol):
    """What the detector reads (agents.navigation.NavigationParams has them): the window
    (s), the net speed below which the robot sits (m/s), the error beyond which a stall
    counts (m), the error decrease over the window that is progress (m/s)."""

    @property
    def stall_window_s(self) -> float: ...
    @property
    def stall_speed(self) -> float: ...
    @property
    def stall_error(self) -> float: ...
    @property
    def stall_progress(self) -> float: ...


@dataclass(frozen=True)
class Stall:
    """A robot that stopped short of its slot: from ``t`` (s), at ``position``."""

    t: float
    robot: int
    position: tuple[float, float]
    error: float  # m from its slot when detected


class StallDetector:
    """Far from the slot, not closing in, and hardly moving, for a whole window."""

    def __init__(self, robot: int, params: StallParams):
        self.robot = robot
        self.params = params
        self.history: deque[tuple[float, float, float, float]] = deque()  # t, x, y, error
        self.stalled = False
        self.stalls: list[Stall] = []

    def update(self, t: float, p, error: float) -> bool:
        """Add a sample; True while stalled (a :class:`Stall` is recorded when it starts)."""
        pp = self.params
        x, y = float(p[0]), float(p[1])
        hist = self.history
        hist.append((t, x, y, float(error)))
        while len(hist) > 2 and t - hist[1][0] >= pp.stall_window_s:
            hist.popleft()
        t0, x0, y0, e0 = hist[0]
        span = t - t0
        if span < pp.stall_window_s - 1e-9:
            return self.stalled
        stalled = (
            error > pp.stall_error
            and math.hypot(x - x0, y - y0) < pp.stall_speed * span
            and e0 - error < pp.stall_progress * span
        )
        if stalled and not self.stalled:
            self.stalls.append(Stall(t, self.robot, (x, y), float(error)))
        self.stalled = stalled
        return stalled
