"""LQR, Lyapunov P, kg, lambda, the L1 nominal steps of CHECKS.md, and the design report."""

import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest
from scipy import signal
from scipy.linalg import solve_continuous_lyapunov

from agents.design import (
    K_LQR,
    LQR_Q_LONG,
    LQR_Q_YAW,
    LQR_R,
    PAPER_K,
    channels,
    design,
    kg,
    l1_lambda,
    lqr_gain,
    lyapunov_P,
)
from agents.margins import design_report
from agents.motion import CONTROLLERS, MotionSpec
from model.robot import linear_model

A, B = linear_model()
ROOT = Path(__file__).resolve().parent.parent


def test_paper_K_closed_loop_poles():
    poles = design(A, B, PAPER_K).to_dict()["closed_loop_poles"]
    expected = [[-101.5689, 0.0], [-1.37604, -0.93610], [-1.37604, 0.93610], [-1.09258, 0.0]]
    for e in expected:
        assert min(np.hypot(p[0] - e[0], p[1] - e[1]) for p in poles) < 1e-3, e


def test_numpy_lqr_matches_checks_and_python_control():
    K = lqr_gain(A, B)
    np.testing.assert_allclose(K[0, :4], [-3.16228, -53.29774, -6.06687, -13.66461], atol=1e-4)
    np.testing.assert_allclose(K[1, 4:], [1.0, 3.17818], atol=1e-4)
    assert np.max(np.abs(K[0, :4] - PAPER_K[0, :4])) < 0.004
    yaw = np.sort(np.linalg.eigvals(A[4:, 4:] - np.outer(B[4:, 1], K[1, 4:])).real)
    np.testing.assert_allclose(yaw, [-62.743, -0.31623], atol=1e-3)
    # The stored constant and the numpy solver against python-control's lqr.
    K_long, _, _ = control.lqr(A[:4, :4], B[:4, :1], LQR_Q_LONG, LQR_R)
    K_yaw, _, _ = control.lqr(A[4:, 4:], B[4:, 1:], LQR_Q_YAW, LQR_R)
    for k in (K, K_LQR):
        np.testing.assert_allclose(k[0, :4], np.ravel(K_long), rtol=1e-9)
        np.testing.assert_allclose(k[1, 4:], np.ravel(K_yaw), rtol=1e-9)


def test_lyapunov_P_and_bPb():
    long, yaw = channels(A, B, PAPER_K)
    P_yaw = lyapunov_P(yaw.Am)
    np.testing.assert_allclose(P_yaw, [[1.78255, 0.02520], [0.02520, 0.00817]], atol=1e-5)
    assert np.isclose(long.b @ lyapunov_P(long.Am) @ long.b, 0.665394, atol=1e-6)
    assert np.isclose(yaw.b @ P_yaw @ yaw.b, 3.21525, atol=1e-5)
    for ch in (long, yaw):
        np.testing.assert_allclose(
            lyapunov_P(ch.Am), solve_continuous_lyapunov(ch.Am.T, -np.eye(len(ch.A))), rtol=1e-10
        )


def test_kg_and_lambda():
    long, yaw = channels(A, B, PAPER_K)
    assert np.isclose(kg(yaw.Am, yaw.b, np.array([1.0, 0.0])), 1.0)
    assert np.isclose(kg(long.Am, long.b, np.eye(4)[0]), -3.162, atol=1e-6)
    # CHECKS.md: ||G||_L1 = 0.08142 (k = 90) and 0.18082 (k = 100), L = 0.6.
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


def test_design_report_has_what_the_summary_needs():
    d = design_report(MotionSpec("l1", A, B, PAPER_K, 0.005))
    assert set(d["margins"]) == set(CONTROLLERS)
    for name, per_channel in d["margins"].items():
        assert set(per_channel) == {"longitudinal", "yaw"}
        for m in per_channel.values():
            assert 1.0 < m["ms"] <= 2.0, name
            assert 0.011 - 1e-9 <= m["delay_margin_s"] < 0.1, name
    assert d["l1_lambda"] == pytest.approx([0.0489, 0.1085], abs=2e-4)
    np.testing.assert_allclose(d["K_lqr"], K_LQR, rtol=1e-9)
    ref = d["l1_reference_margins"]
    assert 0.004 < ref["longitudinal"]["delay_margin_s"] < 0.009
    import json

    json.dumps(d)  # plain numbers only


def test_a_robot_process_needs_neither_scipy_nor_python_control():
    """Building every controller and the design report imports neither (issue 10)."""
    code = (
        "import sys\n"
        "from agents.motion import MotionSpec, make_controller, CONTROLLERS\n"
        "from agents.margins import design_report\n"
        "from model.robot import linear_model, PAPER_K\n"
        "A, B = linear_model()\n"
        "for name in CONTROLLERS:\n"
        "    c = make_controller(MotionSpec(name, A, B, PAPER_K, 0.005))\n"
        "    c.reset([0.0] * 6)\n"
        "    c.step([0.1] * 6, [0.0] * 6)\n"
        "design_report(MotionSpec('l1', A, B, PAPER_K, 0.005))\n"
        "import agents.pid_tuning\n"
        "heavy = [m for m in ('scipy', 'control', 'matplotlib') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"
