"""model/: the nominal robot model shared by agents/ and plant/."""

import numpy as np
import pytest
from scipy.linalg import expm as scipy_expm

from model.discrete import expm, zoh
from model.robot import linear_model


@pytest.mark.parametrize("dt", [0.001, 0.005, 0.01, 0.05, 1.0])
def test_zoh_matches_scipy(dt):
    A, B = linear_model()
    Phi, Gamma = zoh(A, B, dt)
    aug = np.zeros((8, 8))
    aug[:6, :6], aug[:6, 6:] = A, B
    ref = scipy_expm(aug * dt)
    np.testing.assert_allclose(Phi, ref[:6, :6], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(Gamma, ref[:6, 6:], rtol=1e-12, atol=1e-13)


def test_expm_of_a_rotation():
    w = 2.0
    M = np.array([[0.0, -w], [w, 0.0]])
    np.testing.assert_allclose(
        expm(M), [[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]], atol=1e-14
    )
