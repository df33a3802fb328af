"""LQR + disturbance observer: rejects a constant matched disturbance, estimate limited."""

import numpy as np
import pytest
from closed_loop import LinearPlant, cruise, simulate, steady_rms

from agents.dob import DOBController, DOBParams
from agents.motion import LQRController
from model.robot import PAPER_K, linear_model
from plant.uncertainty import PAPER_THETA, Uncertainty

A, B = linear_model()
TS = 0.005


def hold(t):
    return [1.0, 0.0, 0.0, 0.0, 0.5, 0.0]


def test_dob_rejects_a_constant_matched_disturbance():
    bias = (4.0, -0.8)
    plant = LinearPlant(Uncertainty(delta_bias=bias))
    dob = DOBController(A, B, PAPER_K, TS, DOBParams(), 15.0)
    run = simulate(dob, plant, 30.0, hold)
    late = run["t"] > 28.0  # the yaw transient decays with the LQR's slow pole, -0.31
    err = run["X"][late] - run["X_ref"][late]
    assert np.abs(err[:, [0, 4]]).max() < 1e-4  # no steady-state error ...
    np.testing.assert_allclose(run["telemetry"][-1], bias, rtol=1e-4)  # ... d_hat = d
    plant = LinearPlant(Uncertainty(delta_bias=bias))
    lqr = simulate(LQRController(PAPER_K, 15.0), plant, 10.0, hold)
    assert np.abs(lqr["X"][-1, 0] - 1.0) > 0.5  # the LQR alone is pushed away


def test_dob_estimate_stays_within_its_bound():
    """A disturbance beyond d_max: |d_hat| <= d_max at every tick, and it reaches it."""
    plant = LinearPlant(Uncertainty(delta_bias=(3.0, 0.0)))
    dob = DOBController(A, B, PAPER_K, TS, DOBParams(d_max=1.0), 15.0)
    run = simulate(dob, plant, 3.0, hold)
    d = run["telemetry"][:, 0]
    assert np.abs(d).max() <= 1.0 + 1e-12
    assert np.abs(d).max() == pytest.approx(1.0)


def test_dob_tolerates_two_periods_of_actuation_delay():
    unc = Uncertainty(theta=PAPER_THETA, noise_power=(1e-4, 1e-4))
    rms = {}
    for delay in (0, 2):
        dob = DOBController(A, B, PAPER_K, TS, DOBParams(), 15.0)
        run = simulate(dob, LinearPlant(unc), 20.0, cruise, delay=delay)
        assert np.degrees(np.abs(run["X"][:, 1]).max()) < 35.0
        rms[delay] = steady_rms(run, 8.0)
    assert rms[2] < 1.5 * rms[0]


def test_the_observer_learns_torques_sent_later_than_its_lag_margin_only():
    """correct(v, lag): beyond lag_margin_s (default 11 ms) the observer's last step runs
    again with v; within it nothing changes; the margin is the parameter's."""
    X, R = [0.1, 0.02, 0.3, -0.1, 0.2, 0.05], [0.0, 0.0, 0.5, 0.0, 0.3, 0.0]

    def told(lag_s: float, **params) -> tuple:
        c = DOBController(A, B, PAPER_K, TS, DOBParams(**params), 15.0)
        c.reset(X)
        c.step(X, R)
        c.correct((1.5, -0.5), lag_s)
        return c._long.x_hat, c._yaw.x_hat

    kept = told(0.0)
    assert told(0.010) == kept  # within 11 ms
    assert told(0.015) != kept and told(float("inf")) == told(0.015)
    assert told(0.015, lag_margin_s=0.02) == kept  # a wider margin: not learnt
    with pytest.raises(ValueError, match="lag_margin_s"):
        DOBParams(lag_margin_s=-1.0)
