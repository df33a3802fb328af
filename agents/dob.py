"""LQR + a disturbance observer: the linear reference for what L1's adaptation adds.

Per channel, the matched input disturbance d (everything the nominal model does not
explain: theta(t)^T x, delta(t), (w - 1) v) is estimated by an extended-state observer
of the sampled model and cancelled:

* command       v = -K e - d_hat,  e = x - x_ref
* predictor     x_hat[k+1] = Phi x[k] + a_x (x_hat[k] - x[k]) + Gd (v[k] + d_hat[k])
* estimate      d_hat[k] = d_hat[k-1] - l Gd^+ (x_hat[k] - x[k]),  Gd^+ = Gd^T / |Gd|^2

so the one-step prediction error r[k] = x_hat[k] - x[k] obeys r[k+1] = a_x r[k] + Gd
(d_hat[k] - d). Its matched part and d_hat form a second-order loop with characteristic
polynomial z^2 - (1 + a_x - l) z + a_x; placing both roots at z = e^(-omega Ts) gives
a_x = e^(-2 omega Ts) and l = (1 - e^(-omega Ts))^2. A constant d is estimated without
bias (d_hat -> d, r -> 0). ``omega`` per channel is the design parameter, tuned against
the scenario's disturbance under the same robustness constraints as the PID
(agents/pid_tuning.py). The estimate is limited to |d_hat| <= d_max (anti-windup) and the
predictor is driven by the command actually sent (after the wheel torque limit).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.channels import Channel, ChannelPair
from agents.design import SampledChannel, sampled_channels
from agents.native import python_class


@python_class  # its constructor takes any pair of numbers, checked in __post_init__
@dataclass(frozen=True)
class DOBParams:
    """Observer bandwidth omega per channel (rad/s, double pole) and the estimate's bound.

    The defaults are the tuned ones (``python -m agents.pid_tuning``): the largest
    bandwidth whose loop keeps Ms <= 2 and a delay margin of at least 11 ms.
    ``d_max = None`` is the most the wheels can apply (2 wheel_torque_max).
    ``lag_margin_s``: a command applied later than this (or the firmware's) is learnt by the
    observer (:meth:`DOBController.correct`), as L1's ``applied = "auto"``.
    """

    bandwidth: tuple[float, float] = (33.6, 77.2)
    d_max: float | None = None  # N m
    lag_margin_s: float = 0.011

    def __post_init__(self) -> None:
        bw = tuple(float(b) for b in self.bandwidth)
        if len(bw) != 2 or min(bw) <= 0:
            raise ValueError(f"DOBParams.bandwidth: two positive rad/s, got {self.bandwidth}")
        if not self.lag_margin_s >= 0:
            raise ValueError(f"DOBParams.lag_margin_s: must be >= 0 s, got {self.lag_margin_s}")
        object.__setattr__(self, "bandwidth", bw)


@dataclass(frozen=True)
class DOBChannel:
    """One channel's observer constants (numpy; see module docstring)."""

    ch: SampledChannel
    omega: float
    d_max: float

    @property
    def a_x(self) -> float:
        return math.exp(-2.0 * self.omega * self.ch.Ts)

    @property
    def ell(self) -> float:
        return (1.0 - math.exp(-self.omega * self.ch.Ts)) ** 2

    @property
    def Gd_pinv(self) -> np.ndarray:
        """Gd^+: the matched part of a one-step error, in N m."""
        Gd = self.ch.Gd
        return Gd / (Gd @ Gd)


def dob_channels(
    A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float, params: DOBParams, wheel_torque_max
) -> tuple[DOBChannel, DOBChannel]:
    d_max = 2.0 * wheel_torque_max if params.d_max is None else params.d_max
    lon, yaw = (
        DOBChannel(ch, params.bandwidth[c], d_max)
        for c, ch in enumerate(sampled_channels(A, B, K, Ts))
    )
    return lon, yaw


class _Longitudinal(Channel):
    """The observer of [p, theta, p_dot, theta_dot] (plain floats, unrolled)."""

    __slots__ = ("Phi", "Gd", "K", "Gp", "a_x", "ell", "d_max", "x_hat", "d", "x", "x_hat_before")

    def __init__(self, d: DOBChannel):
        ch = d.ch
        self.Phi = tuple(float(a) for a in ch.Phi.ravel())  # row major
        self.Gd = tuple(float(g) for g in ch.Gd)
        self.K = tuple(float(k) for k in ch.K)
        self.Gp = tuple(float(g) for g in d.Gd_pinv)
        self.a_x, self.ell, self.d_max = d.a_x, d.ell, d.d_max
        self.reset((0.0,) * ch.n)

    def reset(self, x: Sequence[float]) -> None:
        self.x_hat = tuple(float(v) for v in x)
        self.x = self.x_hat
        self.x_hat_before = self.x_hat
        self.d = 0.0

    def recommit(self, v: float) -> None:
        """The last commit again with ``v``, the command that drove the plant instead (a lost
        or late command, the firmware's): the observer predicts with the input the plant
        got, so d_hat keeps estimating the disturbance."""
        self.x_hat = self.x_hat_before
        self.commit(v)

    def _estimate(self, err: float) -> float:
        """d_hat[k] = d_hat[k-1] - l Gd^+ r[k], limited to |d_hat| <= d_max."""
        d = self.d - self.ell * err
        lim = self.d_max
        self.d = d = lim if d > lim else (-lim if d < -lim else d)
        return d

    def command(self, X: Sequence[float], R: Sequence[float]) -> float:
        x0, x1, x2, x3 = X[0], X[1], X[2], X[3]
        h0, h1, h2, h3 = self.x_hat
        g0, g1, g2, g3 = self.Gp
        d = self._estimate(g0 * (h0 - x0) + g1 * (h1 - x1) + g2 * (h2 - x2) + g3 * (h3 - x3))
        self.x = (x0, x1, x2, x3)
        k0, k1, k2, k3 = self.K
        return -(k0 * (x0 - R[0]) + k1 * (x1 - R[1]) + k2 * (x2 - R[2]) + k3 * (x3 - R[3])) - d

    def commit(self, v: float) -> None:
        """x_hat[k+1] = Phi x + a_x (x_hat - x) + Gd (v + d_hat), v the command sent."""
        x0, x1, x2, x3 = self.x
        h0, h1, h2, h3 = self.x_hat_before = self.x_hat
        a = self.a_x
        r0, r1, r2, r3 = a * (h0 - x0), a * (h1 - x1), a * (h2 - x2), a * (h3 - x3)
        p00, p01, p02, p03, p10, p11, p12, p13, p20, p21, p22, p23, p30, p31, p32, p33 = self.Phi
        g0, g1, g2, g3 = self.Gd
        drive = v + self.d
        self.x_hat = (
            p00 * x0 + p01 * x1 + p02 * x2 + p03 * x3 + r0 + g0 * drive,
            p10 * x0 + p11 * x1 + p12 * x2 + p13 * x3 + r1 + g1 * drive,
            p20 * x0 + p21 * x1 + p22 * x2 + p23 * x3 + r2 + g2 * drive,
            p30 * x0 + p31 * x1 + p32 * x2 + p33 * x3 + r3 + g3 * drive,
        )


class _Yaw(_Longitudinal):
    """The observer of [psi, psi_dot]."""

    __slots__ = ()

    def command(self, X: Sequence[float], R: Sequence[float]) -> float:
        x0, x1 = X[4], X[5]
        h0, h1 = self.x_hat
        g0, g1 = self.Gp
        d = self._estimate(g0 * (h0 - x0) + g1 * (h1 - x1))
        self.x = (x0, x1)
        k0, k1 = self.K
        return -(k0 * (x0 - R[4]) + k1 * (x1 - R[5])) - d

    def commit(self, v: float) -> None:
        x0, x1 = self.x
        h0, h1 = self.x_hat_before = self.x_hat
        a = self.a_x
        p00, p01, p10, p11 = self.Phi
        g0, g1 = self.Gd
        drive = v + self.d
        self.x_hat = (
            p00 * x0 + p01 * x1 + a * (h0 - x0) + g0 * drive,
            p10 * x0 + p11 * x1 + a * (h1 - x1) + g1 * drive,
        )


class DOBController(ChannelPair[_Longitudinal, _Yaw]):
    """LQR tracking + disturbance observer, both channels."""

    name = "dob"
    columns = ("d_hat_0", "d_hat_1")

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        K: np.ndarray,
        Ts: float,
        params: DOBParams = DOBParams(),
        wheel_torque_max: float = 15.0,
    ):
        self.params = params
        self.design = dob_channels(A, B, K, Ts, params, wheel_torque_max)
        self.wheel_torque_max = float(wheel_torque_max)
        self._long, self._yaw = _Longitudinal(self.design[0]), _Yaw(self.design[1])
        self._lag_margin = params.lag_margin_s

    def correct(self, v: tuple[float, float], lag_s: float) -> None:
        """Beyond ``lag_margin_s`` the observer steps again with the torques that drove the
        robot; within it the late or held command is left to the estimate, as a
        disturbance (docs/model.md, "What drove the robot")."""
        if lag_s > self._lag_margin:
            self._long.recommit(v[0])
            self._yaw.recommit(v[1])

    def telemetry_row(self) -> list[float]:
        return [self._long.d, self._yaw.d]
