"""The brain's fast paths (docs/speed.md, "The brains") against the plain forms they replace:
the speed clip given its first interval, the assignment's enumeration and its array form.
Each must give the same result bit for bit."""

import itertools
import math
import random

import numpy as np
import pytest

from agents import protocol
from agents.safe_motion import _interval, clip_along
from agents.safety import speed_interval


def _clip_reference(rows, v, psi, psi_to, n_hard):
    """SafeMotion.clip_speed as it was (max/min of the intervals)."""
    lo, hi = _interval(rows, math.cos(psi), math.sin(psi))
    if lo > hi:
        lo, hi = speed_interval([r[:2] for r in rows], [r[2] for r in rows], psi, n_hard)
        return min(max(v, lo), hi)
    if abs(psi_to - psi) > 1e-3:
        for h in (0.5 * (psi + psi_to), psi_to):
            lo2, hi2 = _interval(rows, math.cos(h), math.sin(h))
            if max(lo, lo2) <= min(hi, hi2):
                lo, hi = max(lo, lo2), min(hi, hi2)
    return hi if v > hi else lo if v < lo else v


def test_clip_along_equals_clip_speed():
    rng = random.Random(7)
    for _ in range(20000):
        rows = []
        for _ in range(rng.randint(1, 4)):
            a = rng.uniform(-math.pi, math.pi)
            rows.append((math.cos(a), math.sin(a), rng.choice((rng.uniform(-1, 2), 0.0, -0.3))))
        psi = rng.uniform(-4, 4)
        psi_to = psi + rng.choice((0.0, 1e-4, rng.uniform(-3.5, 3.5)))
        v = rng.choice((rng.uniform(-2, 2), 0.0))
        n_hard = rng.randint(0, len(rows))
        lo, hi = _interval(rows, math.cos(psi), math.sin(psi))
        got = clip_along(rows, v, psi, psi_to, lo, hi, n_hard)
        want = _clip_reference(rows, v, psi, psi_to, n_hard)
        assert got == want or (math.isnan(got) and math.isnan(want))
        assert math.copysign(1.0, got) == math.copysign(1.0, want)


def _assign_reference(positions, points):
    """protocol.assign's enumeration and arrays as they were."""
    P = protocol._centred(positions)
    d = protocol._centred(points)
    m, n = len(P), len(d)
    if n <= protocol.ENUMERATE_IN_PYTHON_UP_TO:
        cost = [[(px - dx) ** 2 + (py - dy) ** 2 for dx, dy in d] for px, py in P]
        best, best_cost = None, math.inf
        for mp in itertools.permutations(range(n), m):
            c = sum(cost[i][j] for i, j in enumerate(mp))
            if c < best_cost:
                best, best_cost = mp, c
        return [] if best is None else list(best)
    Pa, da = np.array(P), np.array(d)
    C = (Pa[:, None, 0] - da[None, :, 0]) ** 2 + (Pa[:, None, 1] - da[None, :, 1]) ** 2
    if n <= protocol.ENUMERATE_UP_TO:
        maps = protocol._maps_array(m, n)
        return maps[int(np.argmin(C[np.arange(m), maps].sum(axis=1)))].tolist()
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(C)
    out = [0] * m
    for r, c in zip(rows.tolist(), cols.tolist()):
        out[r] = c
    return out


@pytest.mark.parametrize("sizes", [(1, 2, 3, 4), (5, 6, 7), (8, 12, 30)])
def test_assign_equals_the_plain_enumeration(sizes):
    rng = random.Random(sum(sizes))
    for _ in range(3000 if sizes[0] < 8 else 200):
        n = rng.choice(sizes)
        m = n if rng.random() < 0.7 else rng.randint(1, n)
        P = [(rng.choice((rng.uniform(-9, 9), 0.0, -0.0, 1)), rng.uniform(-9, 9))
             for _ in range(m)]  # fmt: skip
        D = [(rng.choice((rng.uniform(-3, 3), 0.0)), rng.uniform(-3, 3)) for _ in range(n)]
        if rng.random() < 0.1:
            D = [D[0]] * n  # every map ties: the first in lexicographic order
        if rng.random() < 0.1:
            P = [tuple(np.float64(v) for v in p) for p in P]
        assert protocol.assign(P, D) == _assign_reference(P, D)
