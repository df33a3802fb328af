"""The stored PID, DOB and L1 parameters solve the stated tuning problem (agents/pid_tuning.py)."""

import itertools

import numpy as np
import pytest

from agents.dob import DOBParams
from agents.l1 import L1Params
from agents.motion import PIDGains
from agents.pid_tuning import (
    PAPER_NOISE_POWER,
    PAPER_THETA_TERMS,
    TUNED,
    Constraints,
    Problem,
)
from plant.uncertainty import PAPER_THETA

PROBLEM = Problem()
CONS = Constraints()


def test_the_tuning_disturbance_is_the_paper_scenarios():
    assert PAPER_THETA_TERMS == tuple(
        (t.state, t.channel, t.amplitude, t.omega) for t in PAPER_THETA
    )
    assert PAPER_NOISE_POWER == (1e-4, 1e-4)  # scenarios/paper.toml
    assert TUNED == PIDGains()
    assert CONS.ms_max == 2.0 and CONS.delay_margin_min == pytest.approx(0.011)


@pytest.mark.parametrize("channel", [0, 1])
def test_tuned_pid_is_a_constrained_local_optimum(channel):
    g = np.array([TUNED.kp[channel], TUNED.ki[channel], TUNED.kd[channel]])
    best = PROBLEM.pid(channel, g)
    assert best.feasible and best.ms <= 2.0 and best.delay_margin_s >= 0.011
    assert best.cost < 0.25 * PROBLEM.pid(channel, (0.0, 0.0, 0.0)).cost  # well beyond LQR
    blocked = 0
    for k, sign in itertools.product(range(3), (-1, 1)):
        probe = g.copy()
        probe[k] = max(0.0, probe[k] + sign * max(0.02 * probe[k], 0.01))
        if np.allclose(probe, g):
            continue  # on the bound gain >= 0
        ev = PROBLEM.pid(channel, probe)
        if not ev.feasible:
            blocked += 1
            continue
        assert ev.cost >= best.cost * (1 - 1e-4), (k, sign, ev)
    assert blocked >= 1  # a constraint is active: the optimum sits on it


def test_the_issues_pid_gains_are_not_better_within_the_constraints():
    """The review's disturbance-tuned PID (kp [10, 15], ki [3, 5], kd [2, 0])."""
    for c, g in enumerate(((10.0, 3.0, 2.0), (15.0, 5.0, 0.0))):
        ev = PROBLEM.pid(c, g)
        assert (
            not ev.feasible
            or ev.cost > PROBLEM.pid(c, [TUNED.kp[c], TUNED.ki[c], TUNED.kd[c]]).cost
        )


@pytest.mark.parametrize("channel", [0, 1])
def test_dob_bandwidth_and_l1_gamma_are_the_largest_feasible(channel):
    """Both costs fall as the parameter grows; the stored value is where DM reaches 11 ms."""
    w = DOBParams().bandwidth[channel]
    ev = PROBLEM.dob(channel, w)
    assert ev.feasible and not PROBLEM.dob(channel, 1.01 * w).feasible
    assert PROBLEM.dob(channel, 0.9 * w).cost > ev.cost
    assert ev.delay_margin_s == pytest.approx(0.011, rel=2e-3)
    g = L1Params().gamma[channel]
    ev = PROBLEM.l1(channel, g)
    assert ev.feasible and not PROBLEM.l1(channel, 1.01 * g).feasible
    assert PROBLEM.l1(channel, 0.5 * g).cost > ev.cost  # Gamma matters
    assert ev.delay_margin_s == pytest.approx(0.011, rel=2e-3)


def test_l1_with_the_papers_filter_beats_pid_and_dob_in_the_longitudinal_channel():
    """The predicted rms of p under the paper's disturbance, all at DM >= 11 ms, Ms <= 2."""
    lqr = PROBLEM.pid(0, (0.0, 0.0, 0.0)).cost
    pid = PROBLEM.pid(0, (TUNED.kp[0], TUNED.ki[0], TUNED.kd[0])).cost
    dob = PROBLEM.dob(0, DOBParams().bandwidth[0]).cost
    l1 = PROBLEM.l1(0, L1Params().gamma[0]).cost
    assert l1 < dob < pid < lqr
    assert pid < 0.3  # the issue's bound for the tuned PID's rms_steady
