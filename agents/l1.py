"""L1 adaptive motion control, eq. 10-11 of the paper (Hovakimyan & Cao's architecture).

The augmentation acts in tracking-error coordinates. Per channel c (longitudinal,
yaw), with the channel's state x, its reference x_ref, the error e = x - x_ref, the
input gain b and the nominal loop Am = A - b K:

* command           v = -K e + u                     (the LQR tracking loop plus L1's u)
* plant (eq. 10)    x' = A x + b (w v + theta^T x + delta)
* predictor (eq. 11) x_hat' = Am x_hat + b K x_ref + b (w_hat v - v_lqr + theta_hat^T e + sigma_hat)
* adaptive laws     [w_hat, theta_hat, sigma_hat]' = Gamma Proj(., -phi x_tilde^T P b),
  regressor phi = [v / v_max, e, 1], x_tilde = x_hat - x, Am^T P + P Am = -I
* control law       u = -k D(s) (w_hat v - v_lqr + theta_hat^T e + sigma_hat), D(s) = 1/s,
  so u = -C(s) eta_hat with C(s) = w_hat k / (s + w_hat k) (eq. 10-11's low-pass filter).

Why these coordinates (issue 8): written on the absolute state, the regressor held p
(~90 m) and the whole torque including K x_ref (~290 N m); the normalised step then
cancelled Gamma and w_hat, theta_hat adapted on huge signals and ran away under one
period of actuation delay. Here every regressor entry is of the size of the disturbance
or smaller. theta(t)^T x_ref, the part of theta(t)^T x that the reference carries (0.1 p
with p ~ 90 m is ~9 N m), is a matched time-varying disturbance that sigma_hat takes;
theta_hat models the state-proportional uncertainty about the trajectory.

Discretisation at the control period Ts (docs/model.md):

* predictor: exact zero-order hold of the sampled loop (Ad = Phi - Gd K): with no
  uncertainty and nominal estimates x_tilde stays exactly 0;
* adaptation: the gradient law integrated implicitly in the prediction error, the
  normalised step ``dh = -Ts Gamma phi e / (1 + Ts beta phi^T Gamma phi)``,
  ``e = x_tilde^T P b``, ``beta = b^T P Gd``. With the small regressors here
  Ts Gamma beta phi^T phi is about 0.07 (longitudinal) and 0.1 (yaw), so Gamma sets the
  adaptation rate (it no longer cancels); the step still never overshoots the error;
* projection: the operator of section 3.3 on the step per parameter group, then a clamp
  to the outer bound, so the estimates never leave their sets;
* filter: exact discretisation of u' = -k w_hat u - k ((w_hat - 1) v_lqr + theta_hat^T e +
  sigma_hat) over the period;
* torque limit: the command is brought inside the wheel limit, the predictor is driven by
  the limited command and the filter state is reset to what was applied (anti-windup).

``step`` is plain float arithmetic (no numpy): see issue 10 and benchmarks/bench_controllers.py.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.channels import Channel, ChannelPair
from agents.design import SampledChannel, sampled_channels
from agents.native import python_class


def projection(theta: np.ndarray, y: np.ndarray, theta_max: float, eps: float = 0.1) -> np.ndarray:
    """The projection operator Proj(theta, y) of section 3.3 (reference form, numpy).

    With f(theta) = ((eps + 1) |theta|^2 - theta_max^2) / (eps theta_max^2),
    Proj = y - grad f (grad f . y) f / |grad f|^2 when f > 0 and y points
    outwards, y otherwise. Keeps theta inside |theta| <= theta_max.
    """
    f = ((eps + 1.0) * (theta @ theta) - theta_max**2) / (eps * theta_max**2)
    grad = 2.0 * (eps + 1.0) * theta / (eps * theta_max**2)
    gy = grad @ y
    if f > 0.0 and gy > 0.0:
        return y - grad * (gy * f / (grad @ grad))
    return y


def _pair(value, name: str) -> tuple[float, float]:
    """A per-channel pair from a pair or one number for both channels."""
    if isinstance(value, int | float):
        return (float(value), float(value))
    pair = tuple(float(v) for v in value)
    if len(pair) != 2:
        raise ValueError(f"L1Params.{name}: expected one number or two (per channel), got {value}")
    return pair


APPLIED = ("auto", "filter", "predictor", "none")  # L1Params.applied


@python_class  # its constructor takes a float for a pair
@dataclass(frozen=True)
class L1Params:
    """Parameters of the L1 augmentation; per-channel pairs are (longitudinal, yaw).

    ``k``: the filter bandwidths k1, k2 = 90, 100 rad/s of section 4 (CHECKS.md: reading
    k = diag(k1, k2) is an assumption). ``gamma``: adaptation gain of theta_hat and
    sigma_hat, per channel. It sets how fast the predictor error is absorbed, hence the
    loop's delay margin: the defaults are the largest gains whose linearised loop keeps a
    delay margin of 11 ms and Ms <= 2 (``python -m agents.pid_tuning``, the constraints the
    PID and the DOB are tuned under). The paper's 5000 gives 10.6 ms in the longitudinal
    channel and 5.3 ms in yaw, where one control period of delay nearly destabilises it
    (docs/model.md). ``adapt_w``: adapt w_hat (actuator effectiveness, regressor
    v / v_max, v_max the largest channel command, gain ``gamma``) or keep it at 1 when w
    is known (the scenario's w = [1 1]); under actuation delay w_hat's gradient is biased
    low and it drifts (docs/model.md). ``theta_max``, ``w_bounds``, ``sigma_max``:
    projection sets; ``sigma_max = None`` is the most the wheels can apply
    (2 wheel_torque_max). ``eps``: the projection's boundary layer. ``applied``: what the
    controller does when the plant reports that other torques drove the robot than it sent
    (a lost or late command, the firmware's; :meth:`L1Controller.correct`): ``"filter"``
    re-runs the predictor with them and sets the filter's state to what went out (the most
    robust to a command delay), ``"predictor"`` re-runs the predictor only, ``"none"``
    ignores the report; ``"auto"`` is "filter" for torques older than ``lag_margin_s`` (the
    delay the loop is designed to tolerate: the tuning's 11 ms, agents/pid_tuning.py) and
    "none" within it, where the adaptation itself cancels a late or held command best
    (docs/model.md, "What drove the robot").
    """

    gamma: tuple[float, float] = (3912.0, 1317.0)
    theta_max: float = 0.6
    k: tuple[float, float] = (90.0, 100.0)
    w_bounds: tuple[float, float] = (0.5, 1.5)
    sigma_max: float | None = None  # N m
    eps: float = 0.1
    adapt_w: bool = False
    applied: str = "auto"
    lag_margin_s: float = 0.011

    def __post_init__(self) -> None:
        for name in ("gamma", "k"):  # read as given: a float or a pair
            object.__setattr__(self, name, _pair(getattr(self, name), name))
        lo, hi = self.w_bounds
        if not 0.0 < lo < 1.0 < hi:
            raise ValueError(
                f"L1Params.w_bounds: must satisfy 0 < lo < 1 < hi, got {self.w_bounds}"
            )
        if min(self.gamma) < 0 or min(self.k) <= 0 or self.theta_max <= 0 or self.eps <= 0:
            raise ValueError(f"L1Params: gamma >= 0, k > 0, theta_max > 0, eps > 0 ({self})")
        if not self.lag_margin_s >= 0:
            raise ValueError(f"L1Params.lag_margin_s: must be >= 0 s, got {self.lag_margin_s}")
        if self.applied not in APPLIED:
            raise ValueError(f"L1Params.applied: one of {', '.join(APPLIED)}, got {self.applied!r}")
        if self.sigma_max is not None and self.sigma_max <= 0:
            raise ValueError(f"L1Params.sigma_max: must be > 0 N m (or None), got {self.sigma_max}")


@dataclass(frozen=True)
class L1Channel:
    """The constants of one channel's L1 augmentation (numpy; see :class:`L1Controller`)."""

    ch: SampledChannel
    gamma: float
    k: float
    v_max: float  # N m: the channel's largest command, scales w_hat's regressor
    sigma_max: float
    theta_max: float
    w_bounds: tuple[float, float]
    eps: float
    adapt_w: bool

    @property
    def decay(self) -> float:
        """e^(-k Ts): the filter's decay over one period with w_hat = 1."""
        return math.exp(-self.k * self.ch.Ts)

    @property
    def sigma_gain(self) -> float:
        """The normalised step's gain on sigma_hat when only sigma adapts (linearisation)."""
        g = self.gamma * self.ch.Ts
        return g / (1.0 + g * self.ch.beta)


def l1_channels(
    A: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    Ts: float,
    params: L1Params,
    wheel_torque_max: float,
) -> tuple[L1Channel, L1Channel]:
    """Both channels' constants."""
    v_max = 2.0 * wheel_torque_max
    sigma_max = v_max if params.sigma_max is None else params.sigma_max
    lon, yaw = (
        L1Channel(
            ch=ch,
            gamma=params.gamma[c],
            k=params.k[c],
            v_max=v_max,
            sigma_max=sigma_max,
            theta_max=params.theta_max,
            w_bounds=params.w_bounds,
            eps=params.eps,
            adapt_w=params.adapt_w,
        )
        for c, ch in enumerate(sampled_channels(A, B, K, Ts))
    )
    return lon, yaw


def _project_scalar(value: float, step: float, centre: float, bound: float, eps: float) -> float:
    """value + Proj(value, step) on the interval |value - centre| <= bound, then clamped."""
    c = value - centre
    f = ((eps + 1.0) * c * c - bound * bound) / (eps * bound * bound)
    if f > 0.0 and c * step > 0.0:
        step *= 1.0 - f  # the outward part, scaled by f as Proj does (grad f is parallel to c)
    c += step
    if c > bound:
        c = bound
    elif c < -bound:
        c = -bound
    return centre + c


class _ChannelBase(Channel):
    """Constants and estimates common to both channels (plain floats).

    The channels' ``command`` and ``commit`` write the law out in full, without calls to
    helpers: this runs twice per robot per control tick. Every product and sum is the one
    the law's helpers (:func:`_project_scalar`) compute, in the same order, so the
    results are the same bit for bit (tests/test_l1.py checks them against numpy)."""

    __slots__ = (
        "K", "Gd", "Pb", "Ad", "beta", "g", "g_w", "k_Ts", "decay", "v_scale", "sigma_max",
        "theta_max", "w_mid", "w_half", "eps", "w", "theta", "sigma", "u", "x_hat", "x_tilde",
        "phi_v", "phi_e", "ready", "e", "v_lqr", "u_des", "ref_ff", "theta_e", "eps1",
        "sigma2", "eps_sigma2", "theta2", "eps_theta2", "x_hat_before",
    )  # fmt: skip

    def __init__(self, d: L1Channel):
        ch = d.ch
        self.K = tuple(float(k) for k in ch.K)
        self.Gd = tuple(float(g) for g in ch.Gd)
        self.Pb = tuple(float(p) for p in ch.Pb)
        self.Ad = tuple(float(a) for a in ch.Ad.ravel())  # row major
        self.beta = ch.beta
        self.g = d.gamma * ch.Ts  # theta_hat, sigma_hat
        self.g_w = self.g if d.adapt_w else 0.0
        self.k_Ts = d.k * ch.Ts
        self.decay = d.decay
        self.v_scale = 1.0 / d.v_max
        self.sigma_max = d.sigma_max
        self.theta_max = d.theta_max
        self.w_mid = 0.5 * (d.w_bounds[0] + d.w_bounds[1])
        self.w_half = 0.5 * (d.w_bounds[1] - d.w_bounds[0])
        self.eps = d.eps
        # The projections' constants, as _project_scalar and the theta ball compute them.
        self.eps1 = d.eps + 1.0
        self.sigma2 = d.sigma_max * d.sigma_max
        self.eps_sigma2 = d.eps * d.sigma_max * d.sigma_max
        self.theta2 = d.theta_max * d.theta_max
        self.eps_theta2 = d.eps * self.theta2
        self.reset((0.0,) * ch.n)

    def reset(self, x: Sequence[float]) -> None:
        n = len(x)
        self.x_hat = tuple(float(v) for v in x)
        self.w = 1.0
        self.theta = (0.0,) * n
        self.sigma = 0.0
        self.u = 0.0
        self.x_tilde = (0.0,) * n
        self.phi_v = 0.0
        self.phi_e = (0.0,) * n
        self.ready = False  # no regressor yet: nothing to adapt on the first tick
        self.e = (0.0,) * n
        self.v_lqr = self.u_des = self.ref_ff = 0.0
        self.theta_e = 0.0  # theta_hat^T e of the last command
        self.x_hat_before = self.x_hat  # the prediction before the last commit

    def commit(self, v: float) -> None:
        self._predict(self._applied(v))

    def recommit(self, v: float) -> None:
        """The last commit again with ``v``, the command that drove the plant instead (a
        lost or late command held, the firmware's): the predictor (eq. 11) steps with the
        input the plant got, so x_tilde keeps measuring the uncertainty, not the lost
        command; and the filter's state is what went out, as for the torque limit."""
        self.x_hat = self.x_hat_before
        self.commit(v)

    def repredict(self, v: float) -> None:
        """The last commit's prediction again with ``v``; the filter's state stays its own
        output (``applied = "predictor"``)."""
        u = self.u
        self.recommit(v)
        self.u = u

    def _predict(self, drive: float) -> None:
        raise NotImplementedError

    def _adapt_scalars(self, err: float, e2: float) -> float:
        """The normalised step s = err / (1 + beta phi^T Gamma phi) (the implicit gradient
        step's common factor), and its part on w_hat and sigma_hat, with projection
        (:func:`_project_scalar` written out for sigma_hat, centred on 0). Returns s."""
        pv, g, g_w = self.phi_v, self.g, self.g_w
        s = err / (1.0 + self.beta * (g_w * pv * pv + g * (e2 + 1.0)))
        if g_w:
            self.w = _project_scalar(self.w, -g_w * pv * s, self.w_mid, self.w_half, self.eps)
        c = self.sigma  # - 0.0: the centre
        step = -g * s
        if c * step > 0.0:  # outwards: f > 0 near the bound scales it down
            f = (self.eps1 * c * c - self.sigma2) / self.eps_sigma2
            if f > 0.0:
                step *= 1.0 - f
        c += step
        bound = self.sigma_max
        if c > bound:
            c = bound
        elif c < -bound:
            c = -bound
        self.sigma = 0.0 + c  # centre + c (turns -0.0 into 0.0, as it did)
        return s

    def _filter(self, v_lqr: float, theta_e: float) -> float:
        """u' = -k (w_hat u + (w_hat - 1) v_lqr + theta_hat^T e + sigma_hat), exact over Ts;
        returns v = v_lqr + u."""
        w = self.w
        rest = (w - 1.0) * v_lqr + theta_e + self.sigma
        decay = self.decay if w == 1.0 else math.exp(-self.k_Ts * w)
        target = -rest / w
        u_des = self.u_des = target + (self.u - target) * decay
        self.v_lqr = v_lqr
        self.theta_e = theta_e
        return v_lqr + u_des

    def _applied(self, v: float) -> float:
        """Anti-windup (u is what went out) and the predictor's drive K x_ref + u + eta_hat."""
        u = self.u_des if v == self.v_lqr + self.u_des else v - self.v_lqr
        self.u = u
        self.phi_v = v * self.v_scale
        self.phi_e = self.e
        self.ready = True
        return self.ref_ff + u + (self.w - 1.0) * v + self.theta_e + self.sigma


class _Longitudinal(_ChannelBase):
    """[p, theta, p_dot, theta_dot] driven by C_L + C_R: the module's law unrolled for 4 states.

    tests/test_l1.py checks it against a plain numpy implementation of the same law.
    """

    __slots__ = ()

    def command(self, X: Sequence[float], R: Sequence[float]) -> float:
        h0, h1, h2, h3 = self.x_hat
        x0, x1, x2, x3 = X[0], X[1], X[2], X[3]
        t0, t1, t2, t3 = h0 - x0, h1 - x1, h2 - x2, h3 - x3
        self.x_tilde = (t0, t1, t2, t3)
        q0, q1, q2, q3 = self.theta
        if self.ready:  # one implicit gradient step with projection on the estimates
            p0, p1, p2, p3 = self.Pb
            f0, f1, f2, f3 = self.phi_e
            s = self._adapt_scalars(p0 * t0 + p1 * t1 + p2 * t2 + p3 * t3,
                                    f0 * f0 + f1 * f1 + f2 * f2 + f3 * f3)  # fmt: skip
            gs = -self.g * s
            d0, d1, d2, d3 = gs * f0, gs * f1, gs * f2, gs * f3
            # theta_hat's ball |theta| <= theta_max: Proj removes the outward part of the step.
            tmax2 = self.theta2
            n2 = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
            f = (self.eps1 * n2 - tmax2) / self.eps_theta2
            dot = q0 * d0 + q1 * d1 + q2 * d2 + q3 * d3
            if f > 0.0 and dot > 0.0:
                c = f * dot / n2
                d0, d1, d2, d3 = d0 - c * q0, d1 - c * q1, d2 - c * q2, d3 - c * q3
            q0, q1, q2, q3 = q0 + d0, q1 + d1, q2 + d2, q3 + d3
            m2 = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3
            if m2 > tmax2:
                c = math.sqrt(tmax2 / m2)
                q0, q1, q2, q3 = q0 * c, q1 * c, q2 * c, q3 * c
            self.theta = (q0, q1, q2, q3)
        r0, r1, r2, r3 = R[0], R[1], R[2], R[3]
        e0, e1, e2, e3 = x0 - r0, x1 - r1, x2 - r2, x3 - r3
        self.e = (e0, e1, e2, e3)
        k0, k1, k2, k3 = self.K
        self.ref_ff = k0 * r0 + k1 * r1 + k2 * r2 + k3 * r3
        v_lqr = -(k0 * e0 + k1 * e1 + k2 * e2 + k3 * e3)
        return self._filter(v_lqr, q0 * e0 + q1 * e1 + q2 * e2 + q3 * e3)

    def _predict(self, drive: float) -> None:
        self.x_hat_before = self.x_hat
        h0, h1, h2, h3 = self.x_hat
        a00, a01, a02, a03, a10, a11, a12, a13, a20, a21, a22, a23, a30, a31, a32, a33 = self.Ad
        g0, g1, g2, g3 = self.Gd
        self.x_hat = (
            a00 * h0 + a01 * h1 + a02 * h2 + a03 * h3 + g0 * drive,
            a10 * h0 + a11 * h1 + a12 * h2 + a13 * h3 + g1 * drive,
            a20 * h0 + a21 * h1 + a22 * h2 + a23 * h3 + g2 * drive,
            a30 * h0 + a31 * h1 + a32 * h2 + a33 * h3 + g3 * drive,
        )


class _Yaw(_ChannelBase):
    """[psi, psi_dot] driven by C_L - C_R: the module's law unrolled for 2 states."""

    __slots__ = ()

    def command(self, X: Sequence[float], R: Sequence[float]) -> float:
        h0, h1 = self.x_hat
        x0, x1 = X[4], X[5]
        t0, t1 = h0 - x0, h1 - x1
        self.x_tilde = (t0, t1)
        q0, q1 = self.theta
        if self.ready:
            p0, p1 = self.Pb
            f0, f1 = self.phi_e
            s = self._adapt_scalars(p0 * t0 + p1 * t1, f0 * f0 + f1 * f1)
            gs = -self.g * s
            d0, d1 = gs * f0, gs * f1
            tmax2 = self.theta2
            n2 = q0 * q0 + q1 * q1
            f = (self.eps1 * n2 - tmax2) / self.eps_theta2
            dot = q0 * d0 + q1 * d1
            if f > 0.0 and dot > 0.0:
                c = f * dot / n2
                d0, d1 = d0 - c * q0, d1 - c * q1
            q0, q1 = q0 + d0, q1 + d1
            m2 = q0 * q0 + q1 * q1
            if m2 > tmax2:
                c = math.sqrt(tmax2 / m2)
                q0, q1 = q0 * c, q1 * c
            self.theta = (q0, q1)
        r0, r1 = R[4], R[5]
        e0, e1 = x0 - r0, x1 - r1
        self.e = (e0, e1)
        k0, k1 = self.K
        self.ref_ff = k0 * r0 + k1 * r1
        return self._filter(-(k0 * e0 + k1 * e1), q0 * e0 + q1 * e1)

    def _predict(self, drive: float) -> None:
        self.x_hat_before = self.x_hat
        h0, h1 = self.x_hat
        a00, a01, a10, a11 = self.Ad
        g0, g1 = self.Gd
        self.x_hat = (a00 * h0 + a01 * h1 + g0 * drive, a10 * h0 + a11 * h1 + g1 * drive)


class L1Controller(ChannelPair[_Longitudinal, _Yaw]):
    """The L1 adaptive augmentation of the LQR tracking loop, both channels (eq. 10-11)."""

    name = "l1"

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        K: np.ndarray,
        Ts: float,
        params: L1Params = L1Params(),
        wheel_torque_max: float = 15.0,
    ):
        self.params = params
        self.design = l1_channels(A, B, K, Ts, params, wheel_torque_max)
        self.wheel_torque_max = float(wheel_torque_max)
        self._long, self._yaw = _Longitudinal(self.design[0]), _Yaw(self.design[1])
        self._told = params.applied
        self._lag_margin = params.lag_margin_s
        self.columns = (
            *(f"x_tilde_{i}" for i in range(6)),
            "w_hat_0", "w_hat_1",
            *(f"theta_hat_0_{i}" for i in range(4)),
            *(f"theta_hat_1_{i}" for i in range(4, 6)),
            "sigma_hat_0", "sigma_hat_1", "u_ad_0", "u_ad_1",
        )  # fmt: skip

    def correct(self, v: tuple[float, float], lag_s: float) -> None:
        """What drove the robot instead of the last command, sent ``lag_s`` earlier (inf: not
        a command of this brain), per ``params.applied``."""
        told = self._told
        if told == "auto":
            told = "filter" if lag_s > self._lag_margin else "none"
        if told == "filter":
            self._long.recommit(v[0])
            self._yaw.recommit(v[1])
        elif told == "predictor":
            self._long.repredict(v[0])
            self._yaw.repredict(v[1])

    def telemetry_row(self) -> list[float]:
        lo, ya = self._long, self._yaw
        return [
            *lo.x_tilde, *ya.x_tilde, lo.w, ya.w, *lo.theta, *ya.theta,
            lo.sigma, ya.sigma, lo.u, ya.u,
        ]  # fmt: skip

    # Read-only views for tests and dashboards.
    @property
    def estimates(self) -> dict[str, tuple]:
        lo, ya = self._long, self._yaw
        return {
            "w_hat": (lo.w, ya.w),
            "theta_hat": (tuple(lo.theta), tuple(ya.theta)),
            "sigma_hat": (lo.sigma, ya.sigma),
            "x_tilde": (*lo.x_tilde, *ya.x_tilde),
            "u_ad": (lo.u, ya.u),
        }
