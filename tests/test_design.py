"""LQR, Lyapunov P, kg, lambda and the L1 nominal step responses of CHECKS.md."""

import numpy as np
from scipy import signal

from agents.design import PAPER_K, channels, design, kg, l1_lambda, lqr_gain, lyapunov_P
from model.robot import linear_model

A, B = linear_model()


def test_paper_K_closed_loop_poles():
    d = design(A, B, PAPER_K)
    poles = d.to_dict()["closed_loop_poles"]
    long = [p for p in poles if abs(p[0]) > 0.5 and abs(p[0]) < 60 or abs(p[0]) > 100]
    expected = [[-101.5689, 0.0], [-1.37604, -0.93610], [-1.37604, 0.93610], [-1.09258, 0.0]]
    for e in expected:
        assert min(np.hypot(p[0] - e[0], p[1] - e[1]) for p in poles) < 1e-3, e
    assert len(long) >= 4


def test_python_control_lqr_matches_checks():
    K = lqr_gain(A, B)
    np.testing.assert_allclose(K[0, :4], [-3.16228, -53.29774, -6.06687, -13.66461], atol=1e-4)
    np.testing.assert_allclose(K[1, 4:], [1.0, 3.17818], atol=1e-4)
    assert np.max(np.abs(K[0, :4] - PAPER_K[0, :4])) < 0.004
    yaw = np.sort(np.linalg.eigvals(A[4:, 4:] - np.outer(B[4:, 1], K[1, 4:])).real)
    np.testing.assert_allclose(yaw, [-62.743, -0.31623], atol=1e-3)


def test_lyapunov_P_and_bPb():
    long, yaw = channels(A, B, PAPER_K)
    P_yaw = lyapunov_P(yaw.Am)
    np.testing.assert_allclose(P_yaw, [[1.78255, 0.02520], [0.02520, 0.00817]], atol=1e-5)
    assert np.isclose(long.b @ lyapunov_P(long.Am) @ long.b, 0.665394, atol=1e-6)
    assert np.isclose(yaw.b @ P_yaw @ yaw.b, 3.21525, atol=1e-5)
    residual = long.Am.T @ lyapunov_P(long.Am) + lyapunov_P(long.Am) @ long.Am + np.eye(4)
    assert np.abs(residual).max() < 1e-9


def test_kg_and_lambda():
    long, yaw = channels(A, B, PAPER_K)
    assert np.isclose(kg(yaw.Am, yaw.b, np.array([1.0, 0.0])), 1.0)
    assert np.isclose(kg(long.Am, long.b, np.eye(4)[0]), -3.162, atol=1e-6)
    assert np.isclose(l1_lambda(long, 90.0, 0.6), 0.0489, atol=2e-4)
    assert np.isclose(l1_lambda(yaw, 100.0, 0.6), 0.1085, atol=2e-4)


def _l1_nominal_step(ch, k, t):
    """x' = Am x + b u, u' = -k (u - kg r): the L1 loop with w_hat = 1, theta_hat = sigma_hat = 0."""
    n = len(ch.A)
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n], Aa[:n, n], Aa[n, n] = ch.Am, ch.b, -k
    Ba = np.zeros((n + 1, 1))
    Ba[n, 0] = k * kg(ch.Am, ch.b, np.eye(n)[0])
    C = np.zeros((1, n + 1))
    C[0, 0] = 1.0
    _, y = signal.step(signal.StateSpace(Aa, Ba, C, 0.0), T=t)
    return y


def test_l1_nominal_step_responses_match_checks():
    long, yaw = channels(A, B, PAPER_K)
    t = np.linspace(0, 5, 5001)
    idx = [1000, 2000, 3000, 4000, 5000]
    np.testing.assert_allclose(
        _l1_nominal_step(yaw, 100.0, t)[idx],
        [0.26072, 0.45780, 0.60234, 0.70835, 0.78610],
        atol=1e-4,
    )
    np.testing.assert_allclose(
        _l1_nominal_step(long, 90.0, t)[idx],
        [0.17165, 0.60456, 0.86367, 0.96068, 0.98896],
        atol=1e-4,
    )
