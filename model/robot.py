"""The robot's nominal model, shared by its brain (agents/) and the world (plant/).

Eq. 1 of the paper's parameters and its linear form eq. 2.

State ``X = [p, theta, p_dot, theta_dot, psi, psi_dot]`` (eq. 2). The model's
natural inputs are ``v = [C_L + C_R, C_L - C_R]`` (sum and difference of the
wheel torques, N*m); :func:`torques_from_v` and :func:`v_from_torques` convert
to and from the wheel torques ``[C_L, C_R]`` that the plant receives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LONG = slice(0, 4)  # p, theta, p_dot, theta_dot: driven by C_L + C_R
YAW = slice(4, 6)  # psi, psi_dot: driven by C_L - C_R

# Indices into X = [p, theta, p_dot, theta_dot, psi, psi_dot] (eq. 2).
P, THETA, P_DOT, THETA_DOT, PSI, PSI_DOT = range(6)
STATE_NAMES = ("p", "theta", "p_dot", "theta_dot", "psi", "psi_dot")

# The paper's state-feedback gain (section 4), acting on v = [C_L + C_R, C_L - C_R].
# The robot's own balance loop: the agents' LQR and the plant's firmware both start from it.
PAPER_K = np.array(
    [
        [-3.162, -53.294, -6.067, -13.665, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 1.0, 3.241],
    ]
)


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of section 2.1 (SI units)."""

    M: float = 0.8  # wheel mass, kg
    R: float = 0.1  # wheel radius, m
    L: float = 0.5  # axle to centre of mass, m
    J_psi: float = 0.001  # body yaw inertia, kg m^2
    m: float = 10.0  # body mass, kg
    J_phi: float = 0.002  # wheel inertia, kg m^2
    J_P: float = 0.0034  # pendulum inertia, kg m^2
    D: float = 0.5  # wheel track, m
    g: float = 9.8  # the paper's value (9.81 moves the unstable pole to 10.806)
    # Peak torque of one wheel motor, N m (not in the paper). A 10 kg robot on 0.1 m wheels is
    # hoverboard class: direct-drive 6.5 in (0.083 m) hub motors, 250-350 W, rated 5-10 N m
    # continuous and 10-15 N m peak (ODrive "HoverArm" and SimpleFOC forum measurements). The
    # peak, 15 N m per wheel (30 N m on C_L + C_R), is about three times what the paper's
    # disturbance needs at the end of its run (0.1 p with p ~ 90 m: 9 N m in all).
    wheel_torque_max: float = 15.0

    @property
    def a(self) -> float:
        """Translational inertia 2M + 2 J_phi / R^2 + m of eq. 1."""
        return 2 * self.M + 2 * self.J_phi / self.R**2 + self.m

    @property
    def pendulum_inertia(self) -> float:
        """J_P + m L^2 of eq. 1."""
        return self.J_P + self.m * self.L**2

    @property
    def yaw_inertia(self) -> float:
        """R (D M + D J_phi / R^2 + 2 J_psi / D): yaw torque per unit psi_ddot, eq. 1."""
        p = self
        return p.R * (p.D * p.M + p.D * p.J_phi / p.R**2 + 2 * p.J_psi / p.D)


def linear_model(params: RobotParams = RobotParams()) -> tuple[np.ndarray, np.ndarray]:
    """A (6x6) and B (6x2, inputs v = [C_L + C_R, C_L - C_R]) of eq. 2.

    Eq. 1 linearised about upright (theta = 0) and solved for the accelerations.
    """
    p = params
    mL = p.m * p.L
    Jt = p.pendulum_inertia
    det = p.a - mL**2 / Jt  # effective mass once theta_ddot is eliminated
    A = np.zeros((6, 6))
    A[0, 2] = A[1, 3] = A[4, 5] = 1.0
    A[2, 1] = -(mL**2) * p.g / (Jt * det)
    A[3, 1] = (mL * p.g - mL * A[2, 1]) / Jt
    B = np.zeros((6, 2))
    B[2, 0] = 1.0 / (p.R * det)
    B[3, 0] = -mL * B[2, 0] / Jt
    B[5, 1] = 1.0 / p.yaw_inertia
    return A, B


def limit_v(v_sum: float, v_diff: float, wheel_torque_max: float) -> tuple[float, float]:
    """(C_L + C_R, C_L - C_R) brought inside |C_L|, |C_R| <= wheel_torque_max.

    Both wheels are within the limit exactly when |v_sum| + |v_diff| <= 2 wheel_torque_max.
    Balance comes first: v_sum (which holds the robot upright) is clipped to the whole
    range, and the heading command v_diff gets what is left. Plain floats (it runs in every
    controller's step).
    """
    total = 2.0 * wheel_torque_max
    if v_sum > total:
        v_sum = total
    elif v_sum < -total:
        v_sum = -total
    left = total - abs(v_sum)
    if v_diff > left:
        v_diff = left
    elif v_diff < -left:
        v_diff = -left
    return v_sum, v_diff


def torques_from_v(v: np.ndarray) -> np.ndarray:
    """[C_L, C_R] from v = [C_L + C_R, C_L - C_R] (works on (..., 2) arrays)."""
    v = np.asarray(v, dtype=float)
    out = np.empty(v.shape)
    out[..., 0] = (v[..., 0] + v[..., 1]) / 2
    out[..., 1] = (v[..., 0] - v[..., 1]) / 2
    return out


def v_from_torques(torques: np.ndarray) -> np.ndarray:
    """v = [C_L + C_R, C_L - C_R] from wheel torques [C_L, C_R]."""
    c = np.asarray(torques, dtype=float)
    out = np.empty(c.shape)
    out[..., 0] = c[..., 0] + c[..., 1]
    out[..., 1] = c[..., 0] - c[..., 1]
    return out
