"""The robot's onboard firmware: what a real balancing robot does when its brain goes quiet.

Real two-wheeled robots run a balance loop on their motor controller and a
command watchdog: when no wheel command has arrived for ``timeout_s`` (a few
control periods) the onboard loop takes over and holds the robot upright at
zero speed where it is, until commands return. ``mode = "none"`` models a
robot without that loop: it applies no torque and falls.

The onboard loop is the state feedback the robot ships with (the paper's K,
:data:`model.robot.PAPER_K`) on the true state (its own IMU and encoders):
v = -K (X - X_hold), X_hold = [p, 0, 0, 0, psi, 0] taken when it takes over.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.robot import PAPER_K, PSI, P


@dataclass(frozen=True)
class FirmwareConfig:
    mode: str = "hold"  # "hold" or "none"
    timeout_s: float = 0.02
    K: np.ndarray = field(default_factory=PAPER_K.copy)


class Firmware:
    """The command watchdog and onboard balance loop of every robot."""

    def __init__(self, config: FirmwareConfig, n: int) -> None:
        self.config = config
        self.last_command_t = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)
        self.hold = np.zeros((n, 6))
        self.takeovers = 0

    def commanded(self, fresh: np.ndarray, t: float) -> None:
        """Robots whose command arrived for the step starting at ``t``."""
        self.last_command_t[fresh] = t
        self.active[fresh] = False

    def apply(self, v: np.ndarray, X: np.ndarray, t: float) -> np.ndarray:
        """The model inputs v actually applied: the brain's, or the firmware's when it is quiet.

        Returns the mask of robots that the firmware took over at this step.
        """
        quiet = t - self.last_command_t > self.config.timeout_s + 1e-9
        new = quiet & ~self.active
        if new.any():
            self.takeovers += int(new.sum())
            self.hold[new] = 0.0
            self.hold[new, P] = X[new, P]
            self.hold[new, PSI] = X[new, PSI]
            self.active |= new
        if self.active.any():
            a = self.active
            if self.config.mode == "hold":
                v[a] = -(X[a] - self.hold[a]) @ self.config.K.T
            else:
                v[a] = 0.0
        return new
