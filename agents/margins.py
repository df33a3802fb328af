"""Stability margins of every motion controller, per channel, at the plant input.

Each controller's channel, linearised about its nominal operating point (w_hat = 1,
theta_hat = 0, no projection or torque limit active), is a discrete state space from the
channel's tracking error e[k] to its command v[k]::

    s[k+1] = F s[k] + G e[k],   v[k] = H s[k] + J e[k]

built from the very constants the running controller uses (tests/test_margins.py checks
that the pure-float ``step`` and this model agree). The loop is broken at the plant
input: an input u_in enters the sampled plant x[k+1] = Phi x[k] + Gd u_in[k], the
controller (which keeps its own copy of what it commanded) answers v, and L = -v / u_in.
Delays in the command path multiply L by z^-d, so

* ``ms`` = max over frequency of |1 / (1 + L)| (the sensitivity peak; Ms <= 2 means the
  Nyquist curve stays 0.5 away from -1);
* ``delay_margin_s`` = the smallest extra delay that puts a crossover |L| = 1 on -1:
  min over crossovers of ((pi + arg L) mod 2 pi) / omega_c. A loop stable at zero delay
  stays stable for any delay below it.

numpy only, and a few ms per loop: a 300-point log grid (3.7 % apart) up to the Nyquist frequency
with batched solves, then bisection on each crossover and a local refinement of the peak.
python-control computes the same figures in the tests (``control.stability_margins``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.design import CHANNEL_NAMES, SampledChannel, sampled_channels


@dataclass(frozen=True)
class ChannelController:
    """s[k+1] = F s + G e,  v = H s + J e: a controller channel linearised."""

    F: np.ndarray  # (m, m)
    G: np.ndarray  # (m, n)
    H: np.ndarray  # (m,)
    J: np.ndarray  # (n,)


def lqr_channel(ch: SampledChannel) -> ChannelController:
    """v = -K e."""
    n = ch.n
    return ChannelController(np.zeros((0, 0)), np.zeros((0, n)), np.zeros(0), -ch.K)


def pid_channel(
    ch: SampledChannel, kp: float, ki: float, kd: float, Ts: float
) -> ChannelController:
    """v = -K e + K_pos (kp e_y + ki I) + K_rate kd e_y_dot, I[k] = I[k-1] + Ts e_y[k].

    e_y = -e[pos] (reference minus output). The state is I[k-1].
    """
    pos, rate = ch.tracked, ch.rate
    k_pos, k_rate = ch.K[pos], ch.K[rate]
    n = ch.n
    # Without integral action the integrator is a pole at z = 1 that the loop cannot see.
    F = np.array([[1.0 if ki != 0.0 else 0.0]])
    G = np.zeros((1, n))
    G[0, pos] = -Ts
    H = np.array([k_pos * ki])
    J = -ch.K.copy()
    J[pos] -= k_pos * (kp + ki * Ts)
    J[rate] -= k_rate * kd
    return ChannelController(F, G, H, J)


def l1_channel(d) -> ChannelController:
    """The L1 channel (agents.l1.L1Channel) linearised: only sigma_hat's law is first order.

    State [x_hat (n), sigma_hat, u]. At w_hat = 1 and theta_hat = 0 the terms
    (w_hat - 1) v and theta_hat^T e are second order, and the normalised step's gain on
    sigma_hat is Gamma Ts / (1 + Gamma Ts beta):
    sigma_new = sigma - g (x_hat - x)^T P b, u_new = a u - (1 - a) sigma_new,
    v = -K e + u_new, x_hat_new = Ad x_hat + Gd (u_new + sigma_new).
    """
    ch = d.ch
    n = ch.n
    m = n + 2
    g, a = d.sigma_gain, d.decay
    Pb = ch.Pb
    sig_s = np.zeros(m)
    sig_s[:n], sig_s[n] = -g * Pb, 1.0
    sig_e = g * Pb
    u_s = -(1.0 - a) * sig_s
    u_s[n + 1] += a
    u_e = -(1.0 - a) * sig_e
    F = np.zeros((m, m))
    G = np.zeros((m, n))
    F[:n, :n] = ch.Ad
    F[:n] += np.outer(ch.Gd, u_s + sig_s)
    G[:n] = np.outer(ch.Gd, u_e + sig_e)
    F[n], G[n] = sig_s, sig_e
    F[n + 1], G[n + 1] = u_s, u_e
    return ChannelController(F, G, u_s.copy(), u_e - ch.K)


def dob_channel(d) -> ChannelController:
    """The DOB channel (agents.dob.DOBChannel): state [x_hat (n), d_hat].

    d_new = d - l Gd^+ (x_hat - x), v = -K e - d_new,
    x_hat_new = Phi e + a_x (x_hat - e) + Gd (v + d_new) = (Phi - a_x I - Gd K) e + a_x x_hat.
    """
    ch = d.ch
    n = ch.n
    m = n + 1
    Gp, ell, a_x = d.Gd_pinv, d.ell, d.a_x
    d_s = np.zeros(m)
    d_s[:n], d_s[n] = -ell * Gp, 1.0
    d_e = ell * Gp
    F = np.zeros((m, m))
    G = np.zeros((m, n))
    F[:n, :n] = a_x * np.eye(n)
    G[:n] = ch.Phi - a_x * np.eye(n) - np.outer(ch.Gd, ch.K)
    F[n], G[n] = d_s, d_e
    return ChannelController(F, G, -d_s, -ch.K - d_e)


@dataclass(frozen=True)
class Loop:
    """The loop at the plant input as a state space: x[k+1] = A x + b u_in, L = c x."""

    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    Ts: float

    def response(self, omega: np.ndarray) -> np.ndarray:
        """L(e^(j omega Ts)) on an array of frequencies (rad/s)."""
        z = np.exp(1j * np.asarray(omega, dtype=float) * self.Ts)
        M = z[:, None, None] * np.eye(len(self.A)) - self.A
        rhs = np.broadcast_to(self.b.astype(complex), (len(z), len(self.b)))[..., None]
        return (np.linalg.solve(M, rhs)[..., 0]) @ self.c

    def closed_loop_radius(self) -> float:
        """Spectral radius of the closed loop u_in = v (below 1: stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.A - np.outer(self.b, self.c)))))


def loop_at_plant_input(ch: SampledChannel, ctrl: ChannelController) -> Loop:
    """Plant (Phi, Gd) in series with the controller, output -v."""
    n, m = ch.n, len(ctrl.F)
    A = np.zeros((n + m, n + m))
    A[:n, :n] = ch.Phi
    A[n:, :n] = ctrl.G
    A[n:, n:] = ctrl.F
    b = np.zeros(n + m)
    b[:n] = ch.Gd
    c = -np.concatenate([ctrl.J, ctrl.H])
    return Loop(A, b, c, ch.Ts)


class FrequencyResponse(Protocol):
    """What the margin search needs of a loop: L at an array of frequencies (rad/s)."""

    def response(self, omega: np.ndarray) -> np.ndarray: ...


def _crossing(
    loop: FrequencyResponse, lo: float, hi: float, rounds: int = 2
) -> tuple[float, complex]:
    """(omega, L(omega)) where |L| crosses 1 in [lo, hi]: nested 33-point grids, then linear
    interpolation of log |L| (relative error in omega ~1e-9)."""
    for _ in range(rounds):
        w = np.linspace(lo, hi, 33)
        L = loop.response(w)
        g = np.log(np.abs(L))
        j = int(np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))[0])
        lo, hi, L_lo, L_hi, g_lo, g_hi = w[j], w[j + 1], L[j], L[j + 1], g[j], g[j + 1]
    f = g_lo / (g_lo - g_hi)
    return float(lo + (hi - lo) * f), complex(L_lo + (L_hi - L_lo) * f)


def _peak(loop: FrequencyResponse, w: np.ndarray, S: np.ndarray, rounds: int = 2) -> float:
    """max |1 / (1 + L)| refined around the grid's maximum."""
    i = int(np.argmax(S))
    best = float(S[i])
    lo, hi = w[max(i - 1, 0)], w[min(i + 1, len(w) - 1)]
    for _ in range(rounds):
        fine = np.linspace(lo, hi, 33)
        Sf = 1.0 / np.abs(1.0 + loop.response(fine))
        j = int(np.argmax(Sf))
        best = max(best, float(Sf[j]))
        lo, hi = fine[max(j - 1, 0)], fine[min(j + 1, 32)]
    return best


def margins(loop: Loop, points: int = 300, omega_min: float = 1e-2) -> dict:
    """Ms, the delay margin and the crossovers of a loop (module docstring).

    A closed loop unstable at zero delay has ms = None and delay_margin_s = 0. A loop
    whose |L| never reaches 1 tolerates any delay: delay_margin_s = None.
    """
    nyquist = math.pi / loop.Ts
    if loop.closed_loop_radius() >= 1.0:
        return {"ms": None, "delay_margin_s": 0.0, "stable": False, "crossovers": []}
    w = np.geomspace(omega_min, nyquist * (1 - 1e-9), points)
    L = loop.response(w)
    ms = _peak(loop, w, 1.0 / np.abs(1.0 + L))
    crossovers = []
    above = np.abs(L) > 1.0
    for j in np.flatnonzero(above[1:] != above[:-1]):
        wc, Lc = _crossing(loop, w[j], w[j + 1])
        lag = (math.pi + math.atan2(Lc.imag, Lc.real)) % (2.0 * math.pi)  # phase left to -1
        crossovers.append(
            {"omega_rad_s": wc, "phase_margin_deg": math.degrees(lag), "delay_s": lag / wc}
        )
    dm = min((c["delay_s"] for c in crossovers), default=None)
    return {"ms": ms, "delay_margin_s": dm, "stable": True, "crossovers": crossovers}


def controller_channels(
    spec,
) -> dict[str, tuple[tuple[SampledChannel, ChannelController], ...]]:
    """Every controller's linearised channels for a MotionSpec: {name: ((channel, controller)
    per channel)}."""
    from agents.dob import dob_channels
    from agents.l1 import l1_channels

    A, B, K, Ts = spec.A, spec.B, spec.K, spec.control_period
    chans = sampled_channels(A, B, K, Ts)
    l1 = l1_channels(A, B, K, Ts, spec.l1, spec.wheel_torque_max)
    dob = dob_channels(A, B, K, Ts, spec.dob, spec.wheel_torque_max)
    g = spec.pid
    return {
        "l1": tuple((d.ch, l1_channel(d)) for d in l1),
        "pid": tuple(
            (ch, pid_channel(ch, g.kp[c], g.ki[c], g.kd[c], Ts)) for c, ch in enumerate(chans)
        ),
        "lqr": tuple((ch, lqr_channel(ch)) for ch in chans),
        "dob": tuple((d.ch, dob_channel(d)) for d in dob),
    }


def all_margins(spec) -> dict:
    """``{controller: {channel: {"ms", "delay_margin_s", "stable", "crossovers"}}}``."""
    out = {}
    for name, per_channel in controller_channels(spec).items():
        out[name] = {
            CHANNEL_NAMES[c]: margins(loop_at_plant_input(ch, ctrl))
            for c, (ch, ctrl) in enumerate(per_channel)
        }
    return out


class ContinuousLoop:
    """A loop given by its frequency response L(j omega) (for the continuous reference)."""

    def __init__(self, response: Callable[[np.ndarray], np.ndarray]) -> None:
        self._response = response

    def response(self, omega: np.ndarray) -> np.ndarray:
        return self._response(omega)


def l1_reference_margins(spec, points: int = 300) -> dict:
    """Margins of the continuous L1 reference system (the limit of fast adaptation).

    With the uncertainty estimated exactly, u = -C(s) eta, C = k / (s + k), and the loop at
    the plant input is L = ((s + k) / s) K (sI - A)^-1 b + k / s: the filter alone sets the
    delay margin (about 7-8 ms at k = 90-100 rad/s). No sampling: an upper bound on what
    any implementation with this filter can reach.
    """
    out = {}
    for c, ch in enumerate(sampled_channels(spec.A, spec.B, spec.K, spec.control_period)):
        k = spec.l1.k[c]
        n = ch.n

        def response(omega, ch=ch, k=k, n=n):
            s = 1j * np.atleast_1d(np.asarray(omega, dtype=float))
            M = s[:, None, None] * np.eye(n) - ch.A
            rhs = np.broadcast_to(ch.b.astype(complex), (len(s), n))[..., None]
            kp = np.linalg.solve(M, rhs)[..., 0] @ ch.K
            return (s + k) / s * kp + k / s

        loop = ContinuousLoop(response)
        w = np.geomspace(1e-2, 1e4, points)
        L = response(w)
        ms = _peak(loop, w, 1.0 / np.abs(1.0 + L))
        above = np.abs(L) > 1.0
        delays = []
        for j in np.flatnonzero(above[1:] != above[:-1]):
            wc, Lc = _crossing(loop, w[j], w[j + 1])
            lag = (math.pi + math.atan2(Lc.imag, Lc.real)) % (2.0 * math.pi)
            delays.append(lag / wc)
        out[CHANNEL_NAMES[c]] = {"ms": ms, "delay_margin_s": min(delays, default=None)}
    return out


def design_report(spec) -> dict:
    """The run summary's ``design`` section for a :class:`agents.motion.MotionSpec`.

    K and the LQR comparison, closed-loop poles, the L1 lambda per channel, and
    ``margins[controller][channel] = {"ms", "delay_margin_s", ...}`` for l1, pid, lqr and
    dob at the plant input of the sampled loop (``agents.margins``), plus the margins of
    the continuous L1 reference system (the limit of fast adaptation). About 20 ms.
    """
    from agents.design import channels, design, l1_lambda

    A, B, K = spec.A, spec.B, spec.K
    d = design(A, B, K).to_dict()
    chans = channels(A, B, K)
    d["l1_lambda"] = [l1_lambda(c, k, spec.l1.theta_max) for c, k in zip(chans, spec.l1.k)]
    d["margins"] = all_margins(spec)
    d["l1_reference_margins"] = l1_reference_margins(spec)
    d["margins_at"] = (
        "plant input of the sampled loop (zero-order hold at the control period); "
        "ms = max |1 / (1 + L)|, delay_margin_s = min over crossovers of phase margin / "
        "crossover frequency"
    )
    return d
