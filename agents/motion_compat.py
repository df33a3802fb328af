"""Temporary bridge from the scalar motion interface to the numpy controllers of agents/motion.py.

Removed when the scalar controllers land (agents.motion.MotionSpec / make_controller).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents.l1 import L1Params
from agents.motion import PIDGains
from agents.motion import make_controller as _make_numpy


@dataclass(frozen=True)
class MotionSpec:
    controller: str
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray
    control_period: float
    l1: L1Params = L1Params()
    pid: PIDGains = PIDGains((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    wheel_torque_max: float = math.inf


class _Adapter:
    def __init__(self, spec: MotionSpec) -> None:
        self._c = _make_numpy(spec.controller, spec.A, spec.B, spec.K, spec.control_period,
                              spec.l1, spec.pid)  # fmt: skip
        self.name = self._c.name
        self.columns: tuple[str, ...] = ()

    def reset(self, X: Sequence[float]) -> None:
        self._c.reset(np.array(X, dtype=float))

    def step(self, X: Sequence[float], X_ref: Sequence[float]) -> tuple[float, float]:
        v = self._c.step(np.array(X, dtype=float), np.array(X_ref, dtype=float))
        return float(v[0]), float(v[1])

    def telemetry_row(self) -> list[float]:
        return []


def make_controller(spec: MotionSpec) -> _Adapter:
    return _Adapter(spec)
