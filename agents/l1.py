"""L1 adaptive motion control, eq. 10-11 of the paper (Hovakimyan & Cao's architecture).

Per channel c (longitudinal, yaw) with state x_c, input gain b_c and the
nominal loop Am = A - b K:

* state predictor (eq. 11)  x_hat' = Am x_hat + b (w_hat u + theta_hat^T x + sigma_hat)
* adaptive laws             h_hat' = Gamma Proj(h_hat, -phi x_tilde^T P b),
  with h = [w, theta, sigma], regressor phi = [u, x, 1], x_tilde = x_hat - x,
  Am^T P + P Am = -Q
* control law               u = -k D(s) (w_hat u + theta_hat^T x + sigma_hat - r),
  D(s) = 1/s, r = K x_ref (for a position step this is the paper's kg r).

Discretisation at the control period Ts (sound at any Ts, see docs/model.md):

* predictor: exact zero-order hold of the sampled loop (Phi - Gamma_d K), so
  with no uncertainty and the estimates at their nominal values x_tilde stays 0;
* adaptation: the gradient law integrated implicitly (backward Euler in the
  predictor error), which gives the normalised step
  ``dh = -Gamma Ts phi e / (1 + Gamma Ts beta |phi|^2)``, ``beta = b^T P Gamma_d``.
  Forward Euler with Gamma = 5000 diverges above Ts ~ 1e-4 s (CHECKS.md); this
  step never overshoots the error it corrects, whatever Gamma and Ts;
* projection: the operator of section 3.3 on the gradient, then a clamp to
  the outer bound so a discrete step can never leave the set;
* filter: exact discretisation of u' = -k w_hat u + k (r - theta_hat^T x - sigma_hat).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from agents.design import CHANNELS, lyapunov_P


def projection(theta: np.ndarray, y: np.ndarray, theta_max: float, eps: float = 0.1) -> np.ndarray:
    """The projection operator Proj(theta, y) of section 3.3.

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


@dataclass(frozen=True)
class L1Params:
    """Section 4's values; k (filter bandwidth) per channel is an assumption (CHECKS.md)."""

    gamma: float = 5000.0
    theta_max: float = 0.6
    k: tuple[float, float] = (90.0, 100.0)
    w_bounds: tuple[float, float] = (0.5, 1.5)
    sigma_max: float = 20.0  # N m
    eps: float = 0.1


class L1Controller:
    """The L1 adaptive augmentation of the state feedback -K x for both channels."""

    name = "l1"

    def __init__(self, A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float, params: L1Params):
        self.params = params
        self.K = K
        self.Ts = Ts
        n = 6
        aug = np.zeros((n + 2, n + 2))
        aug[:n, :n], aug[:n, n:] = A, B
        phi = expm(aug * Ts)
        Phi, Gd = phi[:n, :n], phi[:n, n:]
        self._Ad = Phi - Gd @ K  # sampled nominal loop
        self._AdT = self._Ad.T.copy()
        self._GdT = Gd.T.copy()
        # Block-diagonal P (one Lyapunov solve per channel, Q = I).
        P = np.zeros((n, n))
        for c, s in enumerate(CHANNELS):
            Am = A[s, s] - np.outer(B[s, c], K[c, s])
            P[s, s] = lyapunov_P(Am)
        self.P = P
        self._PB = P @ B  # e = x_tilde^T P b per channel
        self._beta = np.einsum("ic,ic->c", self._PB, Gd)  # b^T P Gamma_d
        # Each channel's regressor is [u_c, its own states, 1]: a mask over (2, 8).
        mask = np.zeros((2, 8))
        mask[:, 0] = mask[:, 7] = 1.0
        for c, s in enumerate(CHANNELS):
            mask[c, 1 + s.start : 1 + s.stop] = 1.0
        self._mask = mask
        self._channel_states = [np.arange(s.start, s.stop) + 1 for s in CHANNELS]
        k = np.asarray(params.k, dtype=float)
        self._k = k
        self._minus_k_Ts = -k * Ts
        self.reset(np.zeros(n))

    def reset(self, X: np.ndarray) -> None:
        p = self.params
        self.x_hat = np.array(X, dtype=float)
        # h rows: [w_hat, theta_hat (6, masked), sigma_hat] per channel.
        self.h = np.zeros((2, 8))
        self.h[:, 0] = 1.0
        self.u = np.zeros(2)
        self._phi = None
        self._phi_buf = np.ones((2, 8))
        self.x_tilde = np.zeros(6)
        # Parameter groups (columns of h): w_hat, theta_hat, sigma_hat; each is
        # projected on a ball around its centre with its own radius.
        w_mid = 0.5 * (p.w_bounds[0] + p.w_bounds[1])
        w_half = 0.5 * (p.w_bounds[1] - p.w_bounds[0])
        G = np.zeros((8, 3))
        G[0, 0] = 1.0
        G[1:7, 1] = 1.0
        G[7, 2] = 1.0
        self._groups = G
        self._bounds2 = np.array([w_half, p.theta_max, p.sigma_max]) ** 2
        self._centre = np.zeros((2, 8))
        self._centre[:, 0] = w_mid

    def step(self, X: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
        """v = [C_L + C_R, C_L - C_R] for measured X and reference X_ref."""
        self.x_tilde = self.x_hat - X
        if self._phi is not None:
            self._adapt(self._phi, self.x_tilde @ self._PB)
        h = self.h
        w_hat = h[:, 0]
        rest = h[:, 1:7] @ X + h[:, 7]  # theta_hat^T x + sigma_hat per channel
        r = self.K @ X_ref
        decay = np.exp(self._minus_k_Ts * w_hat)
        target = (r - rest) / w_hat
        self.u = target + (self.u - target) * decay
        self.x_hat = self.x_hat @ self._AdT + (w_hat * self.u + rest) @ self._GdT
        phi = self._phi_buf  # [u, X (masked per channel), 1]
        phi[:, 0] = self.u
        phi[:, 1:7] = X
        phi *= self._mask
        self._phi = phi
        return self.u - self.K @ X

    def _adapt(self, phi: np.ndarray, e: np.ndarray) -> None:
        """One implicit gradient step with projection, for both channels at once.

        The parameters form three groups per channel (w, theta, sigma), each
        with its own bound; ``projection`` is applied group-wise in closed form:
        Proj(c, y) = y - f c (c.y) / |c|^2 when f(c) > 0 and c.y > 0, since
        grad f is parallel to c.
        """
        p = self.params
        g = p.gamma * self.Ts
        norm2 = np.einsum("ij,ij->i", phi, phi)
        step = -(g * e / (1.0 + g * self._beta * norm2))[:, None] * phi
        c = self.h - self._centre
        G = self._groups
        n2 = (c * c) @ G
        dot = (c * step) @ G
        b2 = self._bounds2
        f = ((p.eps + 1.0) * n2 - b2) / (p.eps * b2)
        outward = (f > 0.0) & (dot > 0.0)
        scale = np.where(outward, f * dot / np.where(n2 > 0, n2, 1.0), 0.0)
        new = c + step - (scale @ G.T) * c
        m2 = (new * new) @ G
        shrink = np.where(m2 > b2, np.sqrt(b2 / np.where(m2 > 0, m2, 1.0)), 1.0)
        self.h = new * (shrink @ G.T) + self._centre

    def telemetry(self) -> dict[str, np.ndarray]:
        """Predictor error and the estimates of w, theta, sigma per channel."""
        return {
            "x_tilde": self.x_tilde.copy(),
            "w_hat": self.h[:, 0].copy(),
            "theta_hat": self.h[:, 1:7].copy(),
            "sigma_hat": self.h[:, 7].copy(),
            "u_ad": self.u.copy(),
        }
