"""Motion controllers behind one interface: LQR, PID and L1 adaptive.

Each controller maps the robot's measured state X (eq. 2) and a reference
state X_ref = [p_ref, 0, p_dot_ref, 0, psi_ref, 0] to the torque command
v = [C_L + C_R, C_L - C_R]. The balancing state feedback -K (X - X_ref) is
common to all three; PID and L1 add their own action on top of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.l1 import L1Controller, L1Params

# Indices of the tracked outputs per channel: position p and heading psi,
# and of their rates.
TRACKED = (0, 4)
RATES = (2, 5)


class MotionController(Protocol):
    name: str

    def reset(self, X: np.ndarray) -> None: ...

    def step(self, X: np.ndarray, X_ref: np.ndarray) -> np.ndarray: ...

    def telemetry(self) -> dict[str, np.ndarray]: ...


class LQRController:
    """v = -K (X - X_ref): the paper's state feedback alone."""

    name = "lqr"

    def __init__(self, K: np.ndarray):
        self.K = K

    def reset(self, X: np.ndarray) -> None:
        pass

    def step(self, X: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
        return self.K @ (X_ref - X)

    def telemetry(self) -> dict[str, np.ndarray]:
        return {}


@dataclass(frozen=True)
class PIDGains:
    """Per channel (position, heading): kp, ki, kd scale the LQR's own P and D gains.

    u_pid = K[c, pos] (kp e + ki integral(e)) + K[c, rate] kd e_dot, e = ref - y,
    so PID with zero gains is the LQR, and the integral removes the steady
    error an LQR leaves under a persistent disturbance. Tuned by
    ``agents.pid_tuning`` (ITAE of the nominal unit step).
    """

    kp: tuple[float, float]
    ki: tuple[float, float]
    kd: tuple[float, float]


class PIDController:
    """The PID baseline of section 4 on top of the balancing feedback."""

    name = "pid"

    def __init__(self, K: np.ndarray, Ts: float, gains: PIDGains, integral_limit: float = 5.0):
        self.K = K
        self.Ts = Ts
        self.gains = gains
        self._kp = np.array(gains.kp)
        self._ki = np.array(gains.ki)
        self._kd = np.array(gains.kd)
        self._Kpos = np.array([K[0, TRACKED[0]], K[1, TRACKED[1]]])
        self._Krate = np.array([K[0, RATES[0]], K[1, RATES[1]]])
        self.integral_limit = integral_limit
        self.reset(np.zeros(6))

    def reset(self, X: np.ndarray) -> None:
        self.integral = np.zeros(2)
        self.terms = np.zeros((3, 2))

    def step(self, X: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
        e = X_ref[list(TRACKED)] - X[list(TRACKED)]
        e_dot = X_ref[list(RATES)] - X[list(RATES)]
        # Clamped integrator: a simple anti-windup for long saturating manoeuvres.
        self.integral = np.clip(
            self.integral + e * self.Ts, -self.integral_limit, self.integral_limit
        )
        p_term = self._Kpos * self._kp * e
        i_term = self._Kpos * self._ki * self.integral
        d_term = self._Krate * self._kd * e_dot
        self.terms = np.stack([p_term, i_term, d_term])
        return self.K @ (X_ref - X) + p_term + i_term + d_term

    def telemetry(self) -> dict[str, np.ndarray]:
        return {"p_term": self.terms[0], "i_term": self.terms[1], "d_term": self.terms[2]}


def make_controller(
    name: str,
    A: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    Ts: float,
    l1: L1Params,
    pid: PIDGains,
) -> MotionController:
    """The controller a scenario names: "lqr", "pid" or "l1"."""
    if name == "lqr":
        return LQRController(K)
    if name == "pid":
        return PIDController(K, Ts, pid)
    if name == "l1":
        return L1Controller(A, B, K, Ts, l1)
    raise ValueError(f"unknown controller {name!r} (expected lqr, pid or l1)")
