"""The balancing robot as the world simulates it: eq. 1 with its sin/cos terms kept.

The nominal model (parameters, eq. 2's linear form, the torque maps) lives in
:mod:`model.robot`, shared with the robot's brain; this module adds what only
the world needs.
"""

from __future__ import annotations

import numpy as np

from model.robot import RobotParams


def nonlinear_accelerations(
    params: RobotParams, X: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """p_ddot, theta_ddot, psi_ddot of eq. 1 with the sin/cos terms kept.

    a p'' + mL cos(th) th'' - mL sin(th) th'^2 = v0 / R
    mL cos(th) p'' + (J_P + m L^2) th'' - m g L sin(th) = 0
    yaw as in eq. 1. ``X`` is (n, 6), ``v`` is (n, 2).
    """
    p = params
    mL = p.m * p.L
    th, thd = X[:, 1], X[:, 3]
    c, s = np.cos(th), np.sin(th)
    f1 = v[:, 0] / p.R + mL * s * thd**2
    f2 = p.m * p.g * p.L * s
    a11, a12, a22 = p.a, mL * c, p.pendulum_inertia
    det = a11 * a22 - a12**2
    p_dd = (a22 * f1 - a12 * f2) / det
    th_dd = (a11 * f2 - a12 * f1) / det
    psi_dd = v[:, 1] / p.yaw_inertia
    return p_dd, th_dd, psi_dd
