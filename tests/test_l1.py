"""L1 adaptive control (eq. 10-11): projection, nominal behaviour, convergence, soundness."""

import numpy as np
import pytest

from agents.design import PAPER_K
from agents.l1 import L1Controller, L1Params, projection
from model.robot import linear_model, torques_from_v
from plant.uncertainty import ThetaTerm, Uncertainty
from plant.world import World, WorldConfig

A, B = linear_model()
TS = 0.005


def one_robot(uncertainty=Uncertainty(), physics_dt=0.001):
    cfg = WorldConfig(
        initial_states=np.zeros((1, 6)),
        initial_positions=np.zeros((1, 2)),
        robot_radii=np.array([0.5]),
        detection_radii=np.array([3.5]),
        obstacles=np.zeros((0, 3)),
        uncertainty=uncertainty,
        control_period=TS,
        physics_dt=physics_dt,
        fall_angle=10.0,
    )
    return World(cfg)


def run(ctrl, world, seconds, reference):
    obs = world.reset(0)
    ctrl.reset(obs.states[0, 2:])
    out = []
    for k in range(int(round(seconds / TS))):
        X = obs.states[0, 2:]
        v = ctrl.step(X, reference(k * TS))
        out.append((k * TS, X.copy(), ctrl.x_tilde.copy(), ctrl.h.copy(), ctrl.u.copy()))
        obs = world.step(torques_from_v(v)[None])
    return out


def test_projection_keeps_estimates_inside_the_bound():
    rng = np.random.default_rng(1)
    theta = np.zeros(3)
    for _ in range(2000):
        y = rng.normal(scale=5.0, size=3)
        theta = theta + 0.05 * projection(theta, y, 0.6, 0.1)
        theta = theta * min(1.0, 0.6 / max(np.linalg.norm(theta), 1e-12))
        assert np.linalg.norm(theta) <= 0.6 + 1e-12
    inner = np.array([0.1, 0.0, 0.0])
    y = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(projection(inner, y, 0.6), y)  # f < 0: untouched
    edge = np.array([0.6, 0.0, 0.0])  # f = 1: the outward part is removed
    assert projection(edge, np.array([1.0, 1.0, 0.0]), 0.6)[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(
        projection(edge, np.array([-1.0, 1.0, 0.0]), 0.6), [-1.0, 1.0, 0.0]
    )


def test_controller_estimates_stay_in_bounds_under_huge_disturbance():
    unc = Uncertainty(delta_bias=(80.0, -80.0))
    ctrl = L1Controller(A, B, PAPER_K, TS, L1Params())
    out = run(ctrl, one_robot(unc), 3.0, lambda t: np.zeros(6))
    p = L1Params()
    for _, _, _, h, _ in out:
        assert np.all((h[:, 0] >= p.w_bounds[0] - 1e-9) & (h[:, 0] <= p.w_bounds[1] + 1e-9))
        assert np.all(np.linalg.norm(h[:, 1:7], axis=1) <= p.theta_max + 1e-9)
        assert np.all(np.abs(h[:, 7]) <= p.sigma_max + 1e-9)


def test_nominal_predictor_error_stays_zero_and_matches_the_step_oracle():
    """No uncertainty, estimates at w=1, theta=sigma=0: x_tilde = 0 and the CHECKS.md steps."""
    ctrl = L1Controller(A, B, PAPER_K, TS, L1Params())
    ref = np.array([1.0, 0, 0, 0, 1.0, 0])
    out = run(ctrl, one_robot(), 5.0, lambda t: ref)
    assert max(np.abs(x_tilde).max() for _, _, x_tilde, _, _ in out) < 1e-9
    assert max(np.abs(h[:, 1:]).max() for *_, h, _ in out) < 1e-9
    p = {round(t, 6): X[0] for t, X, *_ in out}
    psi = {round(t, 6): X[4] for t, X, *_ in out}
    # Sampled at 5 ms against the continuous oracle: within 1% of the unit step.
    for t, want in zip((1, 2, 3, 4), (0.17165, 0.60456, 0.86367, 0.96068)):
        assert p[t] == pytest.approx(want, abs=0.01)
    for t, want in zip((1, 2, 3, 4), (0.26072, 0.45780, 0.60234, 0.70835)):
        assert psi[t] == pytest.approx(want, abs=0.01)


def test_estimates_converge_on_constant_unknowns():
    """Constant theta (on psi) and delta: the estimated uncertainty converges to the true one.

    What the control law cancels is the lumped estimate w_hat u + theta_hat^T x + sigma_hat;
    it converges to w u + theta^T x + delta and x_tilde vanishes. (The individual
    parameters are identifiable only with persistent excitation, and slowly: see docs.)
    """
    theta_psi, bias = 0.3, np.array([0.4, -0.2])
    unc = Uncertainty(
        theta=(ThetaTerm(state=4, channel=1, amplitude=theta_psi, omega=0.0, phase=np.pi / 2),),
        delta_bias=tuple(bias),
    )
    ctrl = L1Controller(A, B, PAPER_K, TS, L1Params())

    def reference(t):
        return np.array([0.0, 0, 0, 0, 1.0 + 0.5 * np.sin(1.3 * t), 0])

    out = run(ctrl, one_robot(unc), 20.0, reference)
    early, late = [], []
    for t, X, x_tilde, h, u in out:
        true = u + np.array([0.0, theta_psi * X[4]]) + bias
        est = h[:, 0] * u + h[:, 1:7] @ X + h[:, 7]
        (late if t > 10.0 else early).append(np.abs(est - true).max())
        if t > 10.0:
            assert np.abs(x_tilde).max() < 1e-3
    assert early[0] > 0.3  # it starts wrong ...
    assert max(late) < 0.02  # ... and ends right


@pytest.mark.parametrize("Ts", [0.001, 0.005, 0.01])
def test_adaptation_is_sound_at_the_control_period(Ts):
    """Gamma = 5000 with the paper's sinusoidal theta: bounded, small tracking error.

    Forward Euler diverges at these periods (CHECKS.md); the implicit step does not.
    """
    global TS
    old, TS = TS, Ts
    try:
        from plant.uncertainty import PAPER_THETA

        ctrl = L1Controller(A, B, PAPER_K, Ts, L1Params())
        world = one_robot(Uncertainty(theta=PAPER_THETA), physics_dt=Ts / 5 if Ts > 0.001 else Ts)
        out = run(ctrl, world, 20.0, lambda t: np.array([5.0, 0, 0, 0, 1.0, 0]))
    finally:
        TS = old
    late = np.array([X for t, X, *_ in out if t > 15.0])
    assert np.all(np.isfinite(late))
    assert np.abs(late[:, 0] - 5.0).max() < 0.05
    assert np.abs(late[:, 4] - 1.0).max() < 0.05
