"""The MotionSpec interface, the wheel torque limit, PID anti-windup."""

import numpy as np
import pytest
from closed_loop import LinearPlant, cruise, one_robot, simulate

from agents.dob import DOBParams
from agents.l1 import L1Params
from agents.motion import (
    CONTROLLERS,
    LQRController,
    MotionSpec,
    PIDController,
    PIDGains,
    make_controller,
)
from model.robot import PAPER_K, RobotParams, limit_v, linear_model, torques_from_v
from plant.uncertainty import PAPER_THETA, Uncertainty

A, B = linear_model()
TS = 0.005


def spec(name, **kw):
    return MotionSpec(name, A, B, PAPER_K, TS, **kw)


def test_the_test_plant_is_the_worlds_linear_model():
    unc = Uncertainty(theta=PAPER_THETA, noise_power=(1e-3, 1e-3), delta_bias=(0.5, 0.1))
    runs = [
        simulate(make_controller(spec("l1")), plant, 3.0, cruise)
        for plant in (LinearPlant(unc), one_robot(unc))
    ]
    np.testing.assert_allclose(runs[0]["X"], runs[1]["X"], rtol=1e-9, atol=1e-12)


def test_default_wheel_torque_limit():
    assert RobotParams().wheel_torque_max == 15.0
    assert spec("lqr").wheel_torque_max == 15.0


@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_controller_keeps_inside_the_wheel_torque_limit(name):
    rng = np.random.default_rng(7)
    ctrl = make_controller(spec(name, wheel_torque_max=4.0))
    ctrl.reset([0.0] * 6)
    for _ in range(2000):
        X = (rng.standard_normal(6) * [5, 0.5, 3, 3, 2, 3]).tolist()
        R = (rng.standard_normal(6) * [5, 0, 1, 0, 2, 1]).tolist()
        v = ctrl.step(X, R)
        assert all(type(x) is float for x in v)
        C = torques_from_v(np.array(v))
        assert np.abs(C).max() <= 4.0 + 1e-12
    # and in closed loop on the paper's disturbance, where a low limit binds now and then
    ctrl = make_controller(spec(name, wheel_torque_max=0.15))
    run = simulate(ctrl, LinearPlant(Uncertainty(theta=PAPER_THETA)), 10.0, cruise, delay=1)
    assert np.abs(run["torques"]).max() <= 0.15 + 1e-12
    assert np.abs(run["torques"]).max() > 0.15 - 1e-9


def test_limit_v_keeps_balance_first():
    assert limit_v(10.0, 5.0, 10.0) == (10.0, 5.0)  # inside: untouched
    assert limit_v(25.0, 10.0, 10.0) == (20.0, 0.0)  # balance takes it all
    assert limit_v(-15.0, 10.0, 10.0) == (-15.0, 5.0)
    assert limit_v(2.0, -30.0, 10.0) == (2.0, -18.0)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_telemetry_columns_match_the_row(name):
    ctrl = make_controller(spec(name))
    ctrl.reset([0.1] * 6)
    ctrl.step([0.2] * 6, [0.0] * 6)
    row = ctrl.telemetry_row()
    assert len(row) == len(ctrl.columns)
    assert all(isinstance(x, float) for x in row)
    assert ctrl.name == name


def test_bad_specs_are_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="unknown controller 'mpc'"):
        make_controller(spec("mpc"))
    with pytest.raises(ValueError, match="wheel_torque_max"):
        make_controller(spec("lqr", wheel_torque_max=0.0))
    with pytest.raises(ValueError, match="w_bounds"):
        L1Params(w_bounds=(1.2, 1.5))
    with pytest.raises(ValueError, match="bandwidth"):
        DOBParams(bandwidth=(10.0, -1.0))
    with pytest.raises(ValueError, match="kp"):
        PIDGains(kp=(1.0,))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_steps_are_deterministic(name):
    rng = np.random.default_rng(1)
    inputs = [
        (rng.standard_normal(6).tolist(), rng.standard_normal(6).tolist()) for _ in range(300)
    ]
    outs = []
    for _ in range(2):
        ctrl = make_controller(spec(name))
        ctrl.reset(inputs[0][0])
        outs.append([ctrl.step(X, R) for X, R in inputs])
    assert outs[0] == outs[1]  # bit for bit


def test_pid_integral_stops_while_the_command_is_saturated():
    """Conditional integration: no wind-up while the limit holds the command."""
    ctrl = PIDController(PAPER_K, TS, PIDGains(kp=(0.0, 0.0), ki=(1.0, 1.0), kd=(0.0, 0.0)), 1.0)
    # Far behind the reference and its model (started there, at rest: it stays there): the
    # command saturates and the integral must not grow.
    ctrl.reset([20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(200):
        ctrl.step([0.0] * 6, [20.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert ctrl.integral[0] == 0.0
    free = PIDController(PAPER_K, TS, PIDGains(kp=(0.0, 0.0), ki=(1.0, 1.0), kd=(0.0, 0.0)), 1e3)
    free.reset([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(200):
        free.step([0.0] * 6, [0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert free.integral[0] == pytest.approx(200 * TS * 0.01)


def test_on_the_nominal_model_the_pid_follows_a_moving_reference_as_the_lqr_does():
    """The PID's longitudinal terms act on the robot's deviation from its reference model,
    the nominal LQR loop's response to X_ref: on the nominal plant that deviation stays 0,
    so from rest the PID commands what the LQR does while the reference runs away (the
    tuned gains, 12x the LQR's, made the robot roll the wrong way 7x as far: the paper's
    robots, 30 mm apart at the start, touched)."""
    from model.discrete import zoh

    Phi, G = zoh(A, B, TS)
    pid = PIDController(PAPER_K, TS, PIDGains(), 15.0, A, B)
    lqr = LQRController(PAPER_K, 15.0)
    x_pid, x_lqr = np.zeros(6), np.zeros(6)
    pid.reset(x_pid.tolist())
    lqr.reset(x_lqr.tolist())
    for k in range(400):
        ref = [0.5 * k * TS, 0.0, 0.5, 0.0, 0.0, 0.0]  # 0.5 m/s from rest
        v_pid = pid.step(x_pid.tolist(), ref)
        v_lqr = lqr.step(x_lqr.tolist(), ref)
        assert v_pid[0] == pytest.approx(v_lqr[0], abs=1e-9), k
        x_pid = Phi @ x_pid + G @ np.array(v_pid)
        x_lqr = Phi @ x_lqr + G @ np.array(v_lqr)
    np.testing.assert_allclose(x_pid[:4], x_lqr[:4], atol=1e-9)


def test_where_the_sampled_lqr_loop_is_unstable_the_pid_has_no_reference_model():
    """At 20 ms the sampled LQR loop (the model) diverges; the PID then runs its
    one-degree-of-freedom law and stays up on the nominal plant, following the reference."""
    from agents.motion import reference_model_stable
    from model.discrete import zoh

    assert reference_model_stable(A, B, PAPER_K, 0.005)
    assert not reference_model_stable(A, B, PAPER_K, 0.02)
    Ts = 0.02
    pid = PIDController(PAPER_K, Ts, PIDGains(), 15.0, A, B)
    assert not pid.two_dof
    Phi, G = zoh(A, B, Ts)
    x = np.zeros(6)
    pid.reset(x.tolist())
    for k in range(500):  # 10 s of 0.3 m/s
        v = pid.step(x.tolist(), [0.3 * k * Ts, 0.0, 0.3, 0.0, 0.0, 0.0])
        x = Phi @ x + G @ np.array(v)
    assert abs(x[0] - 0.3 * 500 * Ts) < 0.05 and abs(x[1]) < 0.1
