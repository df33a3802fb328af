"""Tuning of the PID baseline: the best nominal unit-step ITAE per channel.

Method (stated so the comparison with L1 is fair): for each channel, on the
nominal linear model (no uncertainty) with the same balancing feedback K as
every controller, choose kp, ki, kd in [0, GAIN_MAX] that minimise
ITAE = integral_0^T t |1 - y(t)| dt of the unit step of the tracked output
(position p for the longitudinal channel, heading psi for yaw), T = 10 s,
with a penalty on the torque above the LQR's own peak so the PID wins by
shaping the response, not by a torque the L1 loop is not allowed. Nelder-Mead
from a grid of starts. ``python -m agents.pid_tuning`` re-runs it and prints
the gains stored in :data:`TUNED`; ``tests/test_pid_tuning.py`` checks that
they are a local optimum of the same criterion.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy import signal
from scipy.optimize import minimize

from agents.design import CHANNELS, PAPER_K
from agents.motion import RATES, TRACKED, PIDGains
from model.robot import linear_model

GAIN_MAX = 10.0
HORIZON = 10.0
EFFORT_WEIGHT = 1.0

# Result of ``python -m agents.pid_tuning`` with the paper's K.
TUNED = PIDGains(kp=(0.1222, 0.2349), ki=(0.0, 0.0339), kd=(0.0, 0.0))


def closed_loop(channel: int, gains: tuple[float, float, float], K: np.ndarray = PAPER_K):
    """State space from the step reference r to [y, u] for one channel with PID."""
    A, B = linear_model()
    s = CHANNELS[channel]
    a, b, k = A[s, s], B[s, channel], K[channel, s]
    n = len(a)
    pos = TRACKED[channel] - s.start
    rate = RATES[channel] - s.start
    kp, ki, kd = gains
    Kpos, Krate = k[pos], k[rate]
    # u = -k x + Kpos r + Kpos kp (r - x_pos) + Kpos ki q - Krate kd x_rate
    F = -k.copy()
    F[pos] -= Kpos * kp
    F[rate] -= Krate * kd
    Acl = np.zeros((n + 1, n + 1))
    Acl[:n, :n] = a + np.outer(b, F)
    Acl[:n, n] = b * Kpos * ki
    Acl[n, pos] = -1.0
    Bcl = np.zeros((n + 1, 1))
    Bcl[:n, 0] = b * Kpos * (1 + kp)
    Bcl[n, 0] = 1.0
    C = np.zeros((2, n + 1))
    C[0, pos] = 1.0
    C[1, :n] = F
    C[1, n] = Kpos * ki
    D = np.array([[0.0], [Kpos * (1 + kp)]])
    return signal.StateSpace(Acl, Bcl, C, D)


def cost(channel: int, gains, K: np.ndarray = PAPER_K) -> float:
    """ITAE of the nominal unit step plus the torque-peak penalty."""
    g = np.asarray(gains, dtype=float)
    if np.any(g < 0) or np.any(g > GAIN_MAX):
        return 1e6 + float(np.abs(g).sum())
    sys = closed_loop(channel, tuple(g), K)
    # Without integral action the integrator state is a harmless, unobserved pole at 0.
    n = len(sys.A) - 1
    modes = sys.A if g[1] > 0 else sys.A[:n, :n]
    if np.max(np.linalg.eigvals(modes).real) >= -1e-9:
        return 1e6
    t = np.linspace(0.0, HORIZON, 2001)
    _, y = signal.step(sys, T=t)
    itae = float(np.trapezoid(t * np.abs(1.0 - y[:, 0]), t))
    _, y0 = signal.step(closed_loop(channel, (0.0, 0.0, 0.0), K), T=t)
    peak, peak0 = np.abs(y[:, 1]).max(), np.abs(y0[:, 1]).max()
    return itae + EFFORT_WEIGHT * max(0.0, peak / peak0 - 1.0) ** 2 * 10.0


def tune(channel: int, K: np.ndarray = PAPER_K) -> tuple[float, float, float]:
    best = None
    for start in itertools.product((0.0, 1.0, 4.0), (0.0, 0.5, 2.0), (0.0, 1.0)):
        res = minimize(
            lambda g: cost(channel, g, K),
            start,
            method="Nelder-Mead",
            options={"xatol": 1e-4, "fatol": 1e-7, "maxiter": 2000},
        )
        if best is None or res.fun < best.fun:
            best = res
    return tuple(float(v) for v in np.clip(best.x, 0.0, GAIN_MAX))


if __name__ == "__main__":
    results = [tune(c) for c in range(2)]
    for c, g in enumerate(results):
        print(
            f"channel {c}: kp={g[0]:.4f} ki={g[1]:.4f} kd={g[2]:.4f} cost={cost(c, g):.5f} "
            f"(LQR alone: {cost(c, (0, 0, 0)):.5f})"
        )
    print(
        f"TUNED = PIDGains(kp=({results[0][0]:.4f}, {results[1][0]:.4f}), ki=({results[0][1]:.4f}, {results[1][1]:.4f}), kd=({results[0][2]:.4f}, {results[1][2]:.4f}))"
    )
