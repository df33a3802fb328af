"""Exact zero-order-hold discretisation with numpy alone.

Robot processes must stay light (no scipy at run time), and the matrices here
are tiny (at most 8 x 8) with ||A dt|| well below 1, so scaling and squaring
with a Taylor series is exact to machine precision (tested against
``scipy.linalg.expm``).
"""

from __future__ import annotations

import numpy as np


def expm(M: np.ndarray, terms: int = 18) -> np.ndarray:
    """e^M by scaling and squaring a truncated Taylor series."""
    M = np.asarray(M, dtype=float)
    norm = float(np.abs(M).sum(axis=1).max()) if M.size else 0.0
    squarings = max(0, int(np.ceil(np.log2(norm / 0.5))) if norm > 0.5 else 0)
    S = M / 2.0**squarings
    out = np.eye(len(M))
    term = np.eye(len(M))
    for k in range(1, terms + 1):
        term = term @ S / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) with x[k+1] = Phi x[k] + Gamma u[k] for u held over ``dt``."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    phi = expm(aug * dt)
    return phi[:n, :n], phi[:n, n:]
