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
        self.last_command_t = [0.0] * n
        self.active = np.zeros(n, dtype=bool)
        self.any_active = False
        self.hold = np.zeros((n, 6))
        self.takeovers = 0
        self._KT = np.asarray(config.K, dtype=float).T
        self._capture: list[int] = []  # taken over at this step: hold where they are

    def update(self, fresh: np.ndarray | list[bool], t: float) -> list[int]:
        """Note the robots whose command arrived for the step at ``t`` (``fresh``, per
        robot); return the robots the firmware takes over or hands back at this step."""
        if not self.any_active and isinstance(fresh, list) and all(fresh):
            self.last_command_t = [t] * len(fresh)  # the loop below when every command came
            return []
        switched = []
        limit = t - self.config.timeout_s - 1e-9
        last, active = self.last_command_t, self.active
        for i, got in enumerate(fresh if isinstance(fresh, list) else fresh.tolist()):
            if got:
                last[i] = t
                if active[i]:
                    active[i] = False
                    switched.append(i)
            elif last[i] < limit and not active[i]:
                active[i] = True
                self.takeovers += 1
                self._capture.append(i)
                switched.append(i)
        if switched:
            self.any_active = bool(active.any())
        return switched

    def apply(self, v: np.ndarray, X: np.ndarray) -> None:
        """Replace the commanded v (in place) for the robots the firmware holds."""
        for i in self._capture:
            self.hold[i] = 0.0
            self.hold[i, P] = X[i, P]
            self.hold[i, PSI] = X[i, PSI]
        self._capture = []
        a = self.active
        if self.config.mode == "hold":
            v[a] = -(X[a] - self.hold[a]) @ self._KT
        else:
            v[a] = 0.0
