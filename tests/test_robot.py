"""Plant matrices and poles of eq. 1-2 against CHECKS.md."""

import numpy as np

from model.robot import RobotParams, linear_model, torques_from_v, v_from_torques


def test_eq2_matrices_match_checks():
    A, B = linear_model()
    assert RobotParams().a == 12.0
    assert np.isclose(RobotParams().pendulum_inertia, 2.5034)
    assert np.isclose(A[2, 1], -48.6034, atol=1e-4)
    assert np.isclose(A[3, 1], 116.64815, atol=1e-4)
    assert A[0, 2] == A[1, 3] == A[4, 5] == 1.0
    np.testing.assert_allclose(B[:, 0], [0, 0, 4.96628, -9.91906, 0, 0], atol=1e-5)
    np.testing.assert_allclose(B[:, 1], [0, 0, 0, 0, 0, 19.84127], atol=1e-5)
    mask = np.ones_like(A, dtype=bool)
    mask[[0, 1, 4, 2, 3], [2, 3, 5, 1, 1]] = False
    assert np.all(A[mask] == 0)


def test_open_loop_poles():
    A, _ = linear_model()
    poles = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(poles.real, [-10.80038, 0, 0, 0, 0, 10.80038], atol=1e-4)
    A981, _ = linear_model(RobotParams(g=9.81))
    assert np.isclose(np.max(np.linalg.eigvals(A981).real), 10.806, atol=1e-3)


def test_torque_conversion_round_trip():
    v = np.array([[3.0, -1.0], [0.5, 2.0]])
    np.testing.assert_allclose(v_from_torques(torques_from_v(v)), v)
    np.testing.assert_allclose(torques_from_v(np.array([2.0, 0.0])), [1.0, 1.0])
