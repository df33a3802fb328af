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


@pytest.mark.parametrize("model_noise", [(0.0, 0.0), (1e-3, 2e-3)])
def test_the_scalar_step_of_small_teams_agrees_with_the_vectorised_one(model_noise):
    """Small teams step robot by robot on floats; the vectorised step must give the same."""
    from plant.uncertainty import PAPER_THETA, Uncertainty

    rng = np.random.default_rng(4)
    unc = Uncertainty(w=(0.9, 1.1), theta=PAPER_THETA, noise_power=model_noise,
                      delta_bias=(0.2, -0.1))  # fmt: skip
    X = rng.normal(scale=0.05, size=(3, 6))
    cfg = config(initial_states=X, initial_positions=rng.normal(scale=5, size=(3, 2)),
                 robot_radii=np.full(3, 0.5), detection_radii=np.full(3, 3.5), uncertainty=unc,
                 physics_dt=0.0025, control_period=0.005)  # fmt: skip
    fast, slow = World(cfg), World(cfg)
    assert fast.scalar
    slow.scalar = False
    fast.reset(3)
    slow.reset(3)
    from model.robot import PAPER_K

    for _ in range(400):  # one step at a time from the same state: the same formulas
        tq = (-(fast.S[:, 2:]) @ PAPER_K.T) @ np.array([[0.5, 0.5], [0.5, -0.5]])
        slow.S = fast.S.copy()
        a, b = fast.step(tq), slow.step(tq)
        np.testing.assert_allclose(a.states, b.states, rtol=1e-12, atol=1e-12)
    c_a, c_b = fast.last_clearances(), slow.last_clearances()
    np.testing.assert_allclose(c_a[0], c_b[0], atol=1e-12)
    assert [d.tolist() for d in a.detections] == [d.tolist() for d in b.detections]
