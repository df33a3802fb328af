"""Controller design on the nominal model: LQR gains, poles, Lyapunov P, kg, lambda, margins.

Section 4 of the paper. The two channels of eq. 2 decouple: longitudinal
``[p, theta, p_dot, theta_dot]`` driven by ``C_L + C_R`` and yaw
``[psi, psi_dot]`` driven by ``C_L - C_R``. Everything here is numpy alone: a
robot process builds its controller from these functions and must not import
scipy or python-control (memory budget, start-up time). The tests check every
function against scipy / python-control.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.discrete import expm, zoh
from model.robot import LONG, PAPER_K, YAW

# Weights that python-control's lqr turns into (nearly) the paper's K (CHECKS.md).
LQR_Q_LONG = np.diag([10.0, 100.0, 10.0, 100.0])
LQR_Q_YAW = np.diag([1.0, 10.0])
LQR_R = 1.0

# control.lqr with the weights above on the paper's model (tests/test_design.py recomputes it).
K_LQR = np.array(
    [
        [-3.162277660168371, -53.29773698900266, -6.066869847103035, -13.664605711825324, 0, 0],
        [0.0, 0.0, 0.0, 0.0, 1.0000000000000044, 3.178175577277002],
    ]
)

CHANNELS = (LONG, YAW)
CHANNEL_NAMES = ("longitudinal", "yaw")
# Per channel, the positions (inside the channel's states) of the tracked output and its rate:
# p and p_dot for the longitudinal channel, psi and psi_dot for yaw.
TRACKED = (0, 0)
RATES = (2, 1)


def care(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """X solving A^T X + X A - X B R^-1 B^T X + Q = 0, from the Hamiltonian's stable subspace.

    The textbook method (Laub 1979) in numpy; exact to ~1e-12 for these small systems.
    """
    n = len(A)
    Rinv = np.linalg.inv(np.atleast_2d(R))
    H = np.block([[A, -B @ Rinv @ B.T], [-Q, -A.T]])
    w, V = np.linalg.eig(H)
    stable = V[:, w.real < 0]
    if stable.shape[1] != n:
        raise ValueError("care: the Hamiltonian has eigenvalues on the imaginary axis")
    X = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    return 0.5 * (X + X.T)


def lqr_gain(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K (2x6) of the LQR per channel with the weights above (what ``control.lqr`` gives)."""
    K = np.zeros((2, 6))
    for c, (s, Q) in enumerate(zip(CHANNELS, (LQR_Q_LONG, LQR_Q_YAW))):
        b = B[s, c : c + 1]
        X = care(A[s, s], b, Q, np.array([[LQR_R]]))
        K[c, s] = (b.T @ X / LQR_R).ravel()
    return K


def gain(name: str, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The state-feedback gain a scenario asks for: "paper" or "lqr"."""
    if name == "paper":
        return PAPER_K.copy()
    if name == "lqr":
        return lqr_gain(A, B)
    raise ValueError(f"unknown gain {name!r} (expected 'paper' or 'lqr')")


def sorted_poles(poles: np.ndarray) -> list[list[float]]:
    """Poles as [re, im] pairs, most negative real part first (stable order)."""
    p = sorted(np.asarray(poles, dtype=complex), key=lambda z: (round(z.real, 9), z.imag))
    return [[float(z.real), float(z.imag)] for z in p]


@dataclass(frozen=True)
class Channel:
    """One decoupled channel of eq. 10: x' = Am x + b (w u + theta^T x + sigma)."""

    A: np.ndarray
    b: np.ndarray  # (n,)
    K: np.ndarray  # (n,)

    @property
    def Am(self) -> np.ndarray:
        """A_m = A - b K (eq. 10)."""
        return self.A - np.outer(self.b, self.K)


def channels(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> tuple[Channel, Channel]:
    """The longitudinal and yaw channels of (A, B, K)."""
    lon, yaw = (
        Channel(A[s, s].copy(), B[s, c].copy(), K[c, s].copy()) for c, s in enumerate(CHANNELS)
    )
    return lon, yaw


def lyapunov_P(Am: np.ndarray, Q: np.ndarray | None = None) -> np.ndarray:
    """P solving Am^T P + P Am = -Q (section 3.3), Q = I by default.

    Solved as the linear system (I kron Am^T + Am^T kron I) vec(P) = -vec(Q): at most
    16 unknowns here, so the direct solve is exact and needs no scipy.
    """
    n = len(Am)
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    eye = np.eye(n)
    M = np.kron(eye, Am.T) + np.kron(Am.T, eye)
    P = np.linalg.solve(M, -Q.reshape(-1)).reshape(n, n)
    return 0.5 * (P + P.T)


def kg(Am: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Feed-forward gain kg = -1 / (c^T Am^-1 b) for output y = c^T x (CHECKS.md)."""
    return float(-1.0 / (c @ np.linalg.solve(Am, b)))


@dataclass(frozen=True)
class SampledChannel:
    """A channel sampled at the control period Ts with a zero-order hold.

    ``x[k+1] = Phi x[k] + Gd v[k]``; ``Ad = Phi - Gd K`` is the sampled nominal loop
    (the discrete A_m); ``P`` solves Am^T P + P Am = -I and ``beta = b^T P Gd`` is how
    much one period of a constant input error moves the L1 error signal x_tilde^T P b.
    """

    index: int  # 0: longitudinal, 1: yaw
    states: tuple[int, ...]  # indices into X
    A: np.ndarray
    b: np.ndarray
    K: np.ndarray
    Ts: float
    Phi: np.ndarray
    Gd: np.ndarray
    P: np.ndarray

    @property
    def n(self) -> int:
        return len(self.b)

    @property
    def Am(self) -> np.ndarray:
        return self.A - np.outer(self.b, self.K)

    @property
    def Ad(self) -> np.ndarray:
        return self.Phi - np.outer(self.Gd, self.K)

    @property
    def Pb(self) -> np.ndarray:
        return self.P @ self.b

    @property
    def beta(self) -> float:
        return float(self.Pb @ self.Gd)

    @property
    def tracked(self) -> int:
        return TRACKED[self.index]

    @property
    def rate(self) -> int:
        return RATES[self.index]


_SAMPLED: dict = {}


def sampled_channels(
    A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float
) -> tuple[SampledChannel, SampledChannel]:
    """Both channels of (A, B, K) sampled at Ts (remembered: every controller and the
    design report ask for the same few)."""
    key = (np.asarray(A, float).tobytes(), np.asarray(B, float).tobytes(),
           np.asarray(K, float).tobytes(), float(Ts))  # fmt: skip
    if key not in _SAMPLED:
        _SAMPLED[key] = _sample(A, B, K, Ts)
    return _SAMPLED[key]


def _sample(A, B, K, Ts) -> tuple[SampledChannel, SampledChannel]:
    out = []
    for c, s in enumerate(CHANNELS):
        a, b, k = A[s, s].copy(), B[s, c].copy(), K[c, s].copy()
        Phi, Gd = zoh(a, b[:, None], Ts)
        P = lyapunov_P(a - np.outer(b, k))
        states = tuple(range(s.start, s.stop))
        out.append(SampledChannel(c, states, a, b, k, Ts, Phi, Gd[:, 0], P))
    lon, yaw = out
    return lon, yaw


def impulse_l1_norm(
    A: np.ndarray, b: np.ndarray, C: np.ndarray, t_end: float = 30.0, block: int = 256
) -> np.ndarray:
    """Integral of |C e^(At) b| over [0, t_end] per output row of C (L1 norms), numpy only.

    Trapezoidal rule on a grid whose step starts at 0.02 / rho(A) and doubles every
    ``block`` samples (never beyond 0.05 / the fastest oscillation): a fast mode is finely
    sampled until it has decayed (a mode sampled at lambda dt = 0.04 has by then decayed
    by e^-5). Within a block the states come by doubling, [x_m .. x_2m-1] =
    E^m [x_0 .. x_m-1], so 30 s cost about ten 256-sample blocks instead of 150 000 steps.
    The paper's lambda values agree with a uniform 0.2 ms grid to 1e-6.
    """
    lam = np.linalg.eigvals(A)
    dt = 0.02 / max(float(np.max(np.abs(lam))), 1e-3)
    dt_max = min(0.05 / max(float(np.max(np.abs(lam.imag))), 1e-9), t_end / 100.0)
    x = b.astype(float)
    t, total, y_prev = 0.0, np.zeros(len(C)), np.abs(C @ x)
    while t < t_end:
        E = expm(A * dt)
        X = x[:, None]
        power = E
        while X.shape[1] < block + 1:
            X = np.concatenate([X, power @ X], axis=1)
            power = power @ power
        n = min(block, int(math.ceil((t_end - t) / dt)))
        Y = np.abs(C @ X[:, : n + 1])
        Y[:, 0] = y_prev
        total += dt * (Y.sum(axis=1) - 0.5 * (Y[:, 0] + Y[:, -1]))
        x, y_prev, t = X[:, n], Y[:, -1], t + n * dt
        dt = min(2.0 * dt, dt_max)
    return total


def l1_lambda(ch: Channel, k: float, L: float) -> float:
    """lambda = ||G||_L1 L with G = H (1 - C), H = (sI - Am)^-1 b, C = k / (s + k).

    The L1 stability condition of section 3.3 (w = 1, so C(s) = w k / (s + w k)).
    ||G||_L1 of the vector G is the largest of its states' L1 norms.
    """
    n = len(ch.A)
    # G(s) = H(s) s / (s + k): drive H with u - k z, z' = -k z + u.
    Ag = np.zeros((n + 1, n + 1))
    Ag[:n, :n] = ch.Am
    Ag[:n, n] = -k * ch.b
    Ag[n, n] = -k
    bg = np.zeros(n + 1)
    bg[:n] = ch.b
    bg[n] = 1.0
    norms = impulse_l1_norm(Ag, bg, np.eye(n + 1)[:n])
    return float(norms.max() * L)


@dataclass(frozen=True)
class Design:
    """What the summary reports of a controller design."""

    K: np.ndarray
    K_lqr: np.ndarray
    open_loop_poles: np.ndarray
    closed_loop_poles: np.ndarray
    closed_loop_poles_lqr: np.ndarray

    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "K_lqr": self.K_lqr.tolist(),
            "open_loop_poles": sorted_poles(self.open_loop_poles),
            "closed_loop_poles": sorted_poles(self.closed_loop_poles),
            "closed_loop_poles_lqr": sorted_poles(self.closed_loop_poles_lqr),
        }


def design(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> Design:
    """Poles of the open loop, of A - B K, and of the LQR for comparison."""
    K_lqr = lqr_gain(A, B)
    return Design(
        K=K,
        K_lqr=K_lqr,
        open_loop_poles=np.linalg.eigvals(A),
        closed_loop_poles=np.linalg.eigvals(A - B @ K),
        closed_loop_poles_lqr=np.linalg.eigvals(A - B @ K_lqr),
    )
