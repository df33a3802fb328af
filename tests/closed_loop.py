"""A single robot in closed loop with one motion controller (a helper of the controller tests).

The plant is either plant.world.World with one robot or :class:`LinearPlant`, the same
linear physics without the world's geometry (ten times cheaper; tests/test_motion.py
checks the two agree). An optional delay line holds each wheel command for ``delay``
extra control periods, as a late command on the bus would.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from model.discrete import zoh
from model.robot import linear_model, torques_from_v, v_from_torques
from plant.interface import WorldConfig
from plant.uncertainty import BandLimitedNoise, Uncertainty, theta_matrix
from plant.world import World

TS = 0.005


def one_robot(
    uncertainty: Uncertainty = Uncertainty(),
    Ts: float = TS,
    physics_dt: float | None = None,
    model: str = "linear",
    X0=(0.0,) * 6,
) -> World:
    cfg = WorldConfig(
        initial_states=np.array([X0], dtype=float),
        initial_positions=np.zeros((1, 2)),
        robot_radii=np.array([0.5]),
        detection_radii=np.array([3.5]),
        obstacles=np.zeros((0, 3)),
        uncertainty=uncertainty,
        model=model,
        control_period=Ts,
        physics_dt=Ts if physics_dt is None else physics_dt,
        fall_angle=100.0,  # the tests judge the tilt themselves
    )
    return World(cfg)


class _Observation:
    def __init__(self, X):
        self.states = np.concatenate([[0.0, 0.0], X])[None]


class LinearPlant:
    """Eq. 2 with the uncertainty of plant/uncertainty.py, exact ZOH over the control period:
    World's linear model for one robot with physics_dt = control period."""

    def __init__(self, uncertainty: Uncertainty = Uncertainty(), Ts: float = TS, X0=(0.0,) * 6):
        A, B = linear_model()
        self.Phi, self.Gd = zoh(A, B, Ts)
        self.unc, self.Ts, self.X0 = uncertainty, Ts, np.array(X0, dtype=float)

        class Config:
            control_period = Ts

        self.config = Config

    def reset(self, seed: int) -> _Observation:
        unc = self.unc
        self.X, self.t = self.X0.copy(), 0.0
        self.noise = BandLimitedNoise(
            np.array(unc.noise_power), unc.noise_sample_time,
            np.random.default_rng([seed, 0xD17A]), 1,
        )  # fmt: skip
        return _Observation(self.X)

    def step(self, torques) -> _Observation:
        unc = self.unc
        applied = np.array(unc.w) * v_from_torques(np.asarray(torques, dtype=float)[0])
        applied = applied + self.X @ theta_matrix(unc.theta, self.t) + np.array(unc.delta_bias)
        if any(unc.noise_power):
            applied = applied + self.noise(self.t)[0]
        self.X = self.Phi @ self.X + self.Gd @ applied
        self.t += self.Ts
        return _Observation(self.X)


def simulate(ctrl, world, seconds: float, reference, delay: int = 0, seed: int = 0,
             report: bool = False):  # fmt: skip
    """Run ``seconds``; returns t, X (n, 6), X_ref (n, 6), v (n, 2), applied torques (n, 2).
    ``report``: the controller learns the torques applied over each period when they are
    not the ones it sent (``correct``, as the agent does from SensorReading.applied)."""
    Ts = world.config.control_period
    obs = world.reset(seed)
    X = obs.states[0, 2:].tolist()
    ctrl.reset(X)
    line = deque(np.zeros(2) for _ in range(delay))
    out = {"t": [], "X": [], "X_ref": [], "v": [], "torques": [], "telemetry": []}
    sent = applied = None
    for k in range(int(round(seconds / Ts))):
        t = k * Ts
        R = reference(t)
        if report and sent is not None and not np.array_equal(sent, applied):
            ctrl.correct(tuple(v_from_torques(applied).tolist()), delay * Ts)
        v = ctrl.step(X, R)
        sent = torques_from_v(np.array(v))
        line.append(sent)
        applied = line.popleft()
        for key, val in zip(("t", "X", "X_ref", "v", "torques"), (t, X, list(R), list(v), applied)):
            out[key].append(val)
        out["telemetry"].append(ctrl.telemetry_row())
        obs = world.step(applied[None])
        X = obs.states[0, 2:].tolist()
    return {key: np.array(val) for key, val in out.items()}


def cruise(t: float) -> list[float]:
    """A short formation-like reference: accelerate to 1 m/s, then weave the heading."""
    v = min(t / 2.0, 1.0)
    p = t * t / 4.0 if t < 2.0 else 1.0 + (t - 2.0)
    psi = 0.3 * math.sin(0.4 * t)
    return [p, 0.0, v, 0.0, psi, 0.12 * math.cos(0.4 * t)]


def steady_rms(run, window: float) -> float:
    """rms of the position and heading tracking errors over the last ``window`` seconds."""
    t = run["t"]
    sel = t >= t[-1] - window
    e = run["X"][sel] - run["X_ref"][sel]
    return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 4] ** 2)))
