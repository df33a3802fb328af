"""Controller design on the nominal model: LQR gains, poles, Lyapunov P, kg, lambda.

Section 4 of the paper. The two channels of eq. 2 decouple: longitudinal
``[p, theta, p_dot, theta_dot]`` driven by ``C_L + C_R`` and yaw
``[psi, psi_dot]`` driven by ``C_L - C_R``. Every function here takes plain
numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from model.robot import LONG, PAPER_K, YAW

# Weights that python-control's lqr turns into (nearly) the paper's K (CHECKS.md).
LQR_Q_LONG = np.diag([10.0, 100.0, 10.0, 100.0])
LQR_Q_YAW = np.diag([1.0, 10.0])
LQR_R = 1.0

CHANNELS = (LONG, YAW)


def lqr_gain(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K (2x6) from ``control.lqr`` per channel with the weights above."""
    import control  # imported here: a robot process using the paper's K never needs it

    K = np.zeros((2, 6))
    K_long, _, _ = control.lqr(A[LONG, LONG], B[LONG, :1], LQR_Q_LONG, LQR_R)
    K_yaw, _, _ = control.lqr(A[YAW, YAW], B[YAW, 1:], LQR_Q_YAW, LQR_R)
    K[0, LONG] = np.ravel(K_long)
    K[1, YAW] = np.ravel(K_yaw)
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
    return tuple(
        Channel(A[s, s].copy(), B[s, c].copy(), K[c, s].copy()) for c, s in enumerate(CHANNELS)
    )


def lyapunov_P(Am: np.ndarray, Q: np.ndarray | None = None) -> np.ndarray:
    """P solving Am^T P + P Am = -Q (section 3.3), Q = I by default."""
    Q = np.eye(len(Am)) if Q is None else Q
    return solve_continuous_lyapunov(Am.T, -Q)


def kg(Am: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    """Feed-forward gain kg = -1 / (c^T Am^-1 b) for output y = c^T x (CHECKS.md)."""
    return float(-1.0 / (c @ np.linalg.solve(Am, b)))


def l1_norm(sys, t_end: float = 30.0, n: int = 100001) -> float:
    """L1 norm (integral of |impulse response|) of a stable SISO ``signal.StateSpace``."""
    from scipy import signal

    t = np.linspace(0.0, t_end, n)
    _, y = signal.impulse(sys, T=t)
    return float(np.trapezoid(np.abs(y), t))


def l1_lambda(ch: Channel, k: float, L: float) -> float:
    """lambda = ||G||_L1 L with G = H (1 - C), H = (sI - Am)^-1 b, C = k / (s + k).

    The L1 stability condition of section 3.3 (w = 1, so C(s) = w k / (s + w k)).
    The output is the sum of absolute impulse responses of every state.
    """
    n = len(ch.A)
    # G(s) = H(s) s / (s + k): augment H with the filter's state.
    Ag = np.zeros((n + 1, n + 1))
    Ag[:n, :n] = ch.Am
    Ag[n, n] = -k
    Bg = np.zeros((n + 1, 1))
    Bg[:n, 0] = ch.b
    Bg[n, 0] = 1.0
    # s/(s+k) u = u - k/(s+k) u: drive H with (u - k z) where z' = -k z + u.
    Ag[:n, n] = -k * ch.b
    total = 0.0
    for i in range(n):
        C = np.zeros((1, n + 1))
        C[0, i] = 1.0
        from scipy import signal

        total = max(total, l1_norm(signal.StateSpace(Ag, Bg, C, np.zeros((1, 1)))))
    return total * L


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
    """Poles of the open loop, of A - B K, and of python-control's LQR for comparison."""
    K_lqr = lqr_gain(A, B)
    return Design(
        K=K,
        K_lqr=K_lqr,
        open_loop_poles=np.linalg.eigvals(A),
        closed_loop_poles=np.linalg.eigvals(A - B @ K),
        closed_loop_poles_lqr=np.linalg.eigvals(A - B @ K_lqr),
    )
