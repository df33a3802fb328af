"""The stored PID gains are a local optimum of the stated tuning criterion."""

import itertools

import numpy as np
import pytest

from agents.pid_tuning import TUNED, cost


@pytest.mark.parametrize("channel", [0, 1])
def test_tuned_gains_are_locally_optimal(channel):
    g = np.array([TUNED.kp[channel], TUNED.ki[channel], TUNED.kd[channel]])
    best = cost(channel, g)
    assert best < cost(channel, (0.0, 0.0, 0.0))  # better than the LQR alone
    for k, sign in itertools.product(range(3), (-1, 1)):
        probe = g.copy()
        probe[k] = max(0.0, probe[k] + sign * max(0.1 * probe[k], 0.01))
        if np.allclose(probe, g):
            continue
        assert cost(channel, probe) >= best - 1e-4, (k, sign)
