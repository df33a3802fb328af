"""The plant: determinism, band-limited noise, collisions, falls, nonlinear model."""

from dataclasses import replace

import numpy as np
import pytest

from plant.uncertainty import BandLimitedNoise
from plant.world import World, WorldConfig


def config(**kw):
    base = dict(
        initial_states=np.zeros((2, 6)),
        initial_positions=np.array([[0.0, 0.0], [3.0, 0.0]]),
        robot_radii=np.array([0.5, 0.5]),
        detection_radii=np.array([3.5, 3.5]),
        obstacles=np.array([[0.0, 3.0, 1.0]]),
    )
    base.update(kw)
    return WorldConfig(**base)


def test_band_limited_noise_variance():
    noise = BandLimitedNoise(np.array([0.01, 0.04]), 0.01, np.random.default_rng(0), 1)
    samples = np.array([noise(k * 0.01)[0] for k in range(10000)])
    ratio = samples.var(axis=0) / (np.array([0.01, 0.04]) / 0.01)
    np.testing.assert_allclose(ratio, 1.0, atol=0.05)
    held = [noise(100.0 + k * 0.001)[0, 0] for k in range(5)]
    assert len(set(held[:-1])) == 1 or len(set(held)) <= 2  # held for the sample time


def test_same_seed_same_trajectory_other_seed_differs():
    from plant.uncertainty import Uncertainty

    cfg = config(uncertainty=Uncertainty(noise_power=(1e-3, 1e-3)))
    runs = []
    for seed in (5, 5, 6):
        w = World(cfg)
        w.reset(seed)
        for _ in range(200):
            obs = w.step(np.zeros((2, 2)))
        runs.append(obs.states.copy())
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_detections_collisions_and_clearance():
    w = World(config(initial_positions=np.array([[0.0, 0.0], [0.9, 0.0]])))
    obs = w.reset(0)
    kinds = sorted(obs.detections[0][:, 0])
    assert kinds == [0, 1]  # the obstacle 3 m away and the other robot
    assert w.stats.collisions == 1  # robots 0.9 m apart with radii 0.5: overlapping
    assert w.stats.min_clearance == pytest.approx(-0.1)
    w.step(np.zeros((2, 2)))
    assert w.stats.collisions == 1  # still the same contact, counted once
    far = World(config(initial_positions=np.array([[0.0, -10.0], [30.0, 0.0]])))
    obs = far.reset(0)
    assert len(obs.detections[0]) == 0 and far.stats.collisions == 0


def test_a_robot_that_tips_over_falls_stops_and_becomes_an_obstacle():
    X = np.zeros((2, 6))
    X[0, 1] = 0.3  # leaning, no feedback: it falls
    w = World(config(initial_states=X, fall_angle=0.6))
    w.reset(0)
    for _ in range(400):
        obs = w.step(np.zeros((2, 2)))
    assert obs.fallen[0] and not obs.fallen[1]
    assert w.stats.falls == 1
    frozen = obs.states[0].copy()
    obs = w.step(np.array([[5.0, 5.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(obs.states[0], frozen)
    w2 = World(replace(w.config, initial_positions=np.array([[0.0, 0.0], [3.0, 0.0]])))
    w2.reset(0)
    w2.fallen[0] = True
    assert 2 in w2.observe().detections[1][:, 0]


def test_nonlinear_model_agrees_with_linear_near_upright():
    X = np.zeros((2, 6))
    X[:, 1] = 0.001
    lin = World(config(initial_states=X))
    non = World(config(initial_states=X, model="nonlinear"))
    lin.reset(0)
    non.reset(0)
    for _ in range(20):
        a = lin.step(np.full((2, 2), 0.01))
        b = non.step(np.full((2, 2), 0.01))
    np.testing.assert_allclose(a.states, b.states, atol=1e-5)
