"""Motion controllers behind one interface: LQR, PID, L1 adaptive and LQR + DOB.

Each controller maps the robot's measured state X (eq. 2) and a reference state
X_ref = [p_ref, 0, p_dot_ref, 0, psi_ref, psi_dot_ref] to the torque command
v = (C_L + C_R, C_L - C_R), inside the wheel torque limit. The balancing and tracking
feedback -K (X - X_ref) is common to all four; PID, L1 and DOB add their own action.

``step`` is plain float arithmetic on sequences of six floats (no numpy): it runs once
per robot per 5 ms tick, where a numpy call on a small array costs more than the whole
controller (issue 10), and pure floats in a fixed order keep the in-process and the
one-process-per-robot runs equal bit for bit. Matrices are computed once, in numpy, when
a controller is built (:func:`make_controller`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agents.design import RATES, TRACKED
from agents.dob import DOBController, DOBParams
from agents.l1 import L1Controller, L1Params
from agents.native import python_class
from model.discrete import zoh
from model.robot import RobotParams, limit_v, linear_model

CONTROLLERS = ("l1", "pid", "lqr", "dob")


class MotionController(Protocol):
    name: str

    @property
    def columns(self) -> tuple[str, ...]: ...  # names of the telemetry_row() values

    def reset(self, X: Sequence[float]) -> None: ...

    def step(self, X: Sequence[float], X_ref: Sequence[float]) -> tuple[float, float]: ...

    def correct(self, v: tuple[float, float], lag_s: float) -> None:
        """The last step's command did not drive the robot, ``v`` did (C_L + C_R, C_L - C_R,
        as the plant reports it): a command this brain sent ``lag_s`` before that step
        (lost or late, so the plant held it), or inf: none of its own (the firmware's)."""
        ...

    def telemetry_row(self) -> list[float]: ...


@python_class  # its constructor refuses a bad gain with a clear error, compiled or not
@dataclass(frozen=True)
class PIDGains:
    """Per channel (position, heading): kp, ki, kd scale the LQR's own P and D gains.

    u_pid = K[c, pos] (kp e + ki integral(e)) + K[c, rate] kd e_dot, e = ref - y, on top of
    the LQR's -K (X - X_ref): PID with zero gains is the LQR. The defaults are the tuned
    gains of ``agents.pid_tuning`` (the scenario's disturbance, Ms <= 2, delay margin
    >= 11 ms). ``integral_limit`` bounds |integral(e)| (m s, rad s); with the wheel
    torque limit the integral also stops while it would push the command further out
    (conditional integration).
    """

    kp: tuple[float, float] = (11.42, 134.4)
    ki: tuple[float, float] = (0.0, 2358.0)
    kd: tuple[float, float] = (2.46, 0.4063)
    integral_limit: float = 5.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            pair = tuple(float(v) for v in getattr(self, name))
            if len(pair) != 2:
                raise ValueError(f"PIDGains.{name}: two values (per channel), got {pair}")
            object.__setattr__(self, name, pair)


@dataclass(frozen=True)
class MotionSpec:
    """Everything needed to build a robot's motion controller."""

    controller: str  # "l1" | "pid" | "lqr" | "dob"
    A: np.ndarray  # nominal model (model.robot.linear_model)
    B: np.ndarray
    K: np.ndarray  # state-feedback gain (2 x 6)
    control_period: float  # s
    l1: L1Params = field(default_factory=L1Params)
    pid: PIDGains = field(default_factory=PIDGains)
    dob: DOBParams = field(default_factory=DOBParams)
    wheel_torque_max: float = RobotParams().wheel_torque_max  # N m per wheel


def _channel_rows(K: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return tuple(float(k) for k in K[0, 0:4]), tuple(float(k) for k in K[1, 4:6])


def _lqr_feedback(
    k0: tuple[float, ...], k1: tuple[float, ...], X: Sequence[float], X_ref: Sequence[float]
) -> tuple[float, float]:
    """v = -K (X - X_ref) channel by channel (``_channel_rows``: K's zero blocks skipped)."""
    a, b, c, d = k0
    v0 = -(
        a * (X[0] - X_ref[0])
        + b * (X[1] - X_ref[1])
        + c * (X[2] - X_ref[2])
        + d * (X[3] - X_ref[3])
    )
    e, f = k1
    return v0, -(e * (X[4] - X_ref[4]) + f * (X[5] - X_ref[5]))


class LQRController:
    """v = -K (X - X_ref): the paper's state feedback alone, within the torque limit."""

    name = "lqr"
    columns: tuple[str, ...] = ()

    def __init__(self, K: np.ndarray, wheel_torque_max: float = RobotParams().wheel_torque_max):
        self.K = K
        self._k0, self._k1 = _channel_rows(K)
        self.wheel_torque_max = float(wheel_torque_max)

    def reset(self, X: Sequence[float]) -> None:
        pass

    def step(self, X: Sequence[float], X_ref: Sequence[float]) -> tuple[float, float]:
        v0, v1 = _lqr_feedback(self._k0, self._k1, X, X_ref)
        return limit_v(v0, v1, self.wheel_torque_max)

    def correct(self, v: tuple[float, float], lag_s: float) -> None:
        pass  # no state: nothing learnt from the command that went out

    def telemetry_row(self) -> list[float]:
        return []


def _reference_model(
    A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float
) -> tuple[np.ndarray, np.ndarray]:
    """The PID's reference model x_m' = F x_m + G_r X_ref, the nominal LQR loop sampled at
    ``Ts`` (F = Phi - G K, G_r = G K): its longitudinal 4 x 4 blocks (the channels decouple)."""
    Phi, G = zoh(A, B, Ts)
    return (Phi - G @ K)[:4, :4], (G @ K)[:4, :4]


def reference_model_stable(A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float) -> bool:
    """Whether the PID's reference model is stable: every eigenvalue of F inside the unit
    circle."""
    return _stable(_reference_model(A, B, K, Ts)[0])


def _stable(F: np.ndarray) -> bool:
    return bool(np.max(np.abs(np.linalg.eigvals(F))) < 1.0)


class PIDController:
    """The PID baseline of section 4 on top of the balancing feedback, with anti-windup.

    Longitudinally two degrees of freedom: the PID terms act on the deviation of the robot
    from the nominal LQR loop's response to X_ref (a reference model: the sampled nominal
    plant under -K (x_m - X_ref), started at the measured state), not on X_ref - X. The
    feedback from X, hence Ms, delay margin and disturbance rejection (the tuning), is
    unchanged; the reference response is the LQR's: the stiff loop no longer amplifies the
    balancing robot's non-minimum-phase roll the wrong way when X_ref starts to move (4.9 cm
    instead of 0.7 cm after a 0.3 m/s step: robots started 3 cm apart touched). Yaw keeps
    e = X_ref - X: a double integrator, turning on the spot moves no robot. The model uses
    the unlimited LQR command: while the torque limit holds the robot back, the PID acts on
    the gap. Where the sampled LQR loop is unstable (long control periods), the law is the
    one-degree-of-freedom one (``two_dof`` False).
    """

    name = "pid"
    columns = ("p_0", "p_1", "i_0", "i_1", "d_0", "d_1")

    def __init__(
        self,
        K: np.ndarray,
        Ts: float,
        gains: PIDGains = PIDGains(),
        wheel_torque_max: float = RobotParams().wheel_torque_max,
        A: np.ndarray | None = None,
        B: np.ndarray | None = None,
    ):
        self.K = K
        self.Ts = float(Ts)
        self.gains = gains
        if A is None or B is None:
            A, B = linear_model()
        F, G_r = _reference_model(A, B, K, self.Ts)
        # Each 4 x 4 row-major, as floats.
        self._Fm: tuple[float, ...] = tuple(float(v) for v in F.ravel())
        self._Gm: tuple[float, ...] = tuple(float(v) for v in G_r.ravel())
        # Where the sampled LQR loop is itself unstable (control periods from about 19 ms with
        # the paper's K), the model would diverge: the one-degree-of-freedom law instead
        # (e = X_ref - X), which formation.scenario.warnings says.
        self.two_dof = _stable(F)
        self.wheel_torque_max = float(wheel_torque_max)
        self._k0, self._k1 = _channel_rows(K)
        # Per channel: X index of the tracked output and of its rate, their LQR gains.
        pos = (TRACKED[0], 4 + TRACKED[1])
        rate = (RATES[0], 4 + RATES[1])
        self._pos, self._rate = pos, rate
        self._kp = tuple(float(K[c, pos[c]]) * gains.kp[c] for c in range(2))
        self._ki = tuple(float(K[c, pos[c]]) * gains.ki[c] for c in range(2))
        self._kd = tuple(float(K[c, rate[c]]) * gains.kd[c] for c in range(2))
        self.reset([0.0] * 6)

    def reset(self, X: Sequence[float]) -> None:
        self.integral = [0.0, 0.0]
        self.terms = [0.0] * 6  # p_0, p_1, i_0, i_1, d_0, d_1
        # The reference model starts where the robot is (a bumpless start).
        self.x_m: list[float] = [float(x) for x in X[:4]]

    def step(self, X: Sequence[float], X_ref: Sequence[float]) -> tuple[float, float]:
        v0, v1 = _lqr_feedback(self._k0, self._k1, X, X_ref)
        (p0, p1), (r0, r1) = self._pos, self._rate
        xm = self.x_m if self.two_dof else X_ref
        e0, e1 = xm[p0] - X[p0], X_ref[p1] - X[p1]
        i0 = self.integral[0] + self.Ts * e0
        i1 = self.integral[1] + self.Ts * e1
        lim = self.gains.integral_limit
        i0 = lim if i0 > lim else (-lim if i0 < -lim else i0)
        i1 = lim if i1 > lim else (-lim if i1 < -lim else i1)
        kp, ki, kd = self._kp, self._ki, self._kd
        t = [
            kp[0] * e0,
            kp[1] * e1,
            ki[0] * i0,
            ki[1] * i1,
            kd[0] * (xm[r0] - X[r0]),
            kd[1] * (X_ref[r1] - X[r1]),
        ]
        if self.two_dof:  # the reference model's next state: two sums, in the states' order
            F, G = self._Fm, self._Gm
            x0, x1, x2, x3 = xm[0], xm[1], xm[2], xm[3]
            q0, q1, q2, q3 = X_ref[0], X_ref[1], X_ref[2], X_ref[3]
            self.x_m = [
                (F[k] * x0 + F[k + 1] * x1 + F[k + 2] * x2 + F[k + 3] * x3)
                + (G[k] * q0 + G[k + 1] * q1 + G[k + 2] * q2 + G[k + 3] * q3)
                for k in (0, 4, 8, 12)
            ]
        want0 = v0 + t[0] + t[2] + t[4]
        want1 = v1 + t[1] + t[3] + t[5]
        out0, out1 = limit_v(want0, want1, self.wheel_torque_max)
        # Conditional integration: keep the new integral unless the command saturated and
        # the integral's step points further out.
        if out0 == want0 or (want0 - out0) * ki[0] * e0 < 0.0:
            self.integral[0] = i0
        if out1 == want1 or (want1 - out1) * ki[1] * e1 < 0.0:
            self.integral[1] = i1
        self.terms = t
        return out0, out1

    def correct(self, v: tuple[float, float], lag_s: float) -> None:
        """Nothing to learn: the integral is of the measured error, true whatever drove the
        robot. (Undoing the step's integration, the conditional integration of the torque
        limit, was measured: under a constant command delay every command is applied late,
        so the integral never moved, and the loss and delay runs were no better.)"""

    def telemetry_row(self) -> list[float]:
        return list(self.terms)


def make_controller(spec: MotionSpec) -> MotionController:
    """The controller a :class:`MotionSpec` names: "l1", "pid", "lqr" or "dob"."""
    name, torque = spec.controller, spec.wheel_torque_max
    if torque <= 0:
        raise ValueError(f"wheel_torque_max: must be > 0 N m, got {torque}")
    if name == "lqr":
        return LQRController(spec.K, torque)
    if name == "pid":
        return PIDController(spec.K, spec.control_period, spec.pid, torque, spec.A, spec.B)
    if name == "l1":
        return L1Controller(spec.A, spec.B, spec.K, spec.control_period, spec.l1, torque)
    if name == "dob":
        return DOBController(spec.A, spec.B, spec.K, spec.control_period, spec.dob, torque)
    raise ValueError(f"unknown controller {name!r} (expected {', '.join(CONTROLLERS)})")
