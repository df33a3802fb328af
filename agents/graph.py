"""The interaction graph G(t) of section 3.1 as an adjacency matrix A = [a_ij]."""

from __future__ import annotations

import numpy as np

KINDS = ("complete", "ring", "line", "distance")


def adjacency(kind: str, n: int) -> np.ndarray:
    """Fixed, undirected adjacency (no self loops). "distance" starts complete and
    is cut at run time by :func:`distance_limited`."""
    A = np.zeros((n, n))
    if kind in ("complete", "distance"):
        A[:] = 1.0
    elif kind == "ring":
        for i in range(n):
            A[i, (i + 1) % n] = A[(i + 1) % n, i] = 1.0
    elif kind == "line":
        for i in range(n - 1):
            A[i, i + 1] = A[i + 1, i] = 1.0
    else:
        raise ValueError(f"unknown graph {kind!r} (expected one of {', '.join(KINDS)})")
    np.fill_diagonal(A, 0.0)
    return A


def distance_limited(row: np.ndarray, positions: np.ndarray, i: int, radius: float) -> np.ndarray:
    """a_ij(t) = a_ij if |P_j - P_i| <= radius: the time-varying graph of section 3.1."""
    d = np.hypot(*(positions - positions[i]).T)
    return row * (d <= radius)
