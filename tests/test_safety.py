"""The CBF safety filter: nominal when safe, barriers kept, graceful when infeasible."""

import math

import numpy as np
import pytest

from agents.protocol import heading_reference
from agents.safety import (
    FALLEN_ROBOT,
    OBSTACLE,
    ROBOT,
    SafetyFilter,
    SafetyParams,
    Sensed,
    barrier_rows,
    sensed_from_detections,
    sensed_walls,
    speed_interval,
    stopping_distance,
)
from model.discrete import zoh
from model.geometry import WALL
from model.robot import PAPER_K, linear_model
from plant.contacts import ContactResolver

R = 0.5


def objects(centres, radii, kinds=None, velocities=None, share=None) -> Sensed:
    centres = np.asarray(centres, float).reshape(-1, 2)
    k = len(centres)
    kinds = np.zeros(k, int) if kinds is None else np.asarray(kinds, int)
    return Sensed(
        centres,
        np.asarray(radii, float).reshape(k),
        np.zeros((k, 2)) if velocities is None else np.asarray(velocities, float).reshape(k, 2),
        kinds,
        np.arange(k),
        (np.where(kinds == ROBOT, 0.5, 1.0) if share is None else np.asarray(share, float)),
    )


def test_a_safe_nominal_command_is_returned_unchanged():
    f = SafetyFilter(R)
    V = np.array([0.7, -0.3])
    res = f.filter(np.zeros(2), np.zeros(2), V, objects([[0.0, 3.0]], [1.0]))
    assert not res.active and res.mode == "nominal" and list(res.V) == V.tolist()
    assert res.active_constraints == []
    res = f.filter(np.zeros(2), np.zeros(2), V, Sensed.empty())
    assert not res.active and list(res.V) == V.tolist()


def test_an_unsafe_command_is_cut_to_the_barrier_and_reports_it():
    f = SafetyFilter(R)
    obj = objects([[3.0, 0.0]], [1.0])
    res = f.filter(np.zeros(2), np.zeros(2), np.array([1.5, 0.4]), obj)
    assert res.active and res.mode == "filtered"
    assert res.active_constraints == [(OBSTACLE, 0)]
    h = 3.0 - (R + 1.0 + f.params.margin)  # standing: no stopping distance
    assert res.V[0] == pytest.approx(f.params.gamma * h)  # closing speed = gamma h
    assert res.V[1] == pytest.approx(0.4)  # the tangential part is kept


def test_filtered_commands_meet_every_barrier_on_sampled_states():
    rng = np.random.default_rng(7)
    f = SafetyFilter(R)
    checked = 0
    for _ in range(400):
        k = rng.integers(1, 8)
        ang = rng.uniform(-np.pi, np.pi, k)
        dist = rng.uniform(1.8, 4.0, k)
        centres = np.column_stack([dist * np.cos(ang), dist * np.sin(ang)])
        kinds = rng.choice([OBSTACLE, ROBOT], k)
        obj = objects(centres, np.full(k, 0.5), kinds, rng.normal(scale=0.3, size=(k, 2)))
        v = rng.normal(scale=0.5, size=2)
        f.reset()
        res = f.filter(np.zeros(2), v, rng.uniform(-2, 2, 2), obj)
        assert np.hypot(*res.V) <= f.params.v_max + 1e-9
        if res.mode in ("nominal", "filtered"):
            A, b, h = barrier_rows(np.zeros(2), v, R, obj, f.params, v)
            assert (A @ res.V <= b + 1e-6).all()
            checked += 1
    assert checked > 300


def test_the_barrier_stays_non_negative_for_a_single_integrator():
    """Forward invariance (dh/dt >= -gamma h) on random fields, V followed exactly."""
    rng = np.random.default_rng(3)
    params = SafetyParams(lag=0.0)  # a single integrator has no lag
    for trial in range(20):
        k = 6
        centres = rng.uniform(-6, 6, (k, 2)) + [10.0, 0.0]
        radii = rng.uniform(0.3, 1.2, k)
        p = np.array([0.0, rng.uniform(-3, 3)])
        f = SafetyFilter(R, params)
        obj = objects(centres, radii)
        worst = np.inf
        for _ in range(800):  # 40 s at 20 Hz, straight at the goal through the field
            V_nom = np.array([1.5, 0.0])
            res = f.filter(p, np.zeros(2), V_nom, obj)
            p = p + 0.05 * np.array(res.V)
            clearance = np.hypot(*(centres - p).T) - radii - R
            worst = min(worst, float(clearance.min()))
        assert worst >= params.margin * (1 - 0.05 * params.gamma) - 1e-6, trial


def test_two_robots_halves_add_up_to_the_whole_barrier():
    params = SafetyParams()
    p_i, p_j = np.zeros(2), np.array([2.5, 0.0])
    v_i, v_j = np.array([0.6, 0.1]), np.array([-0.4, 0.2])
    Ai, bi, hi = barrier_rows(p_i, v_i, R, objects([p_j], [R], [ROBOT], [v_j]), params, v_i)
    Aj, bj, hj = barrier_rows(p_j, v_j, R, objects([p_i], [R], [ROBOT], [v_i]), params, v_j)
    assert hi[0] == pytest.approx(hj[0])  # the same pair, the same barrier
    # Each row: a . V <= b; with a_j = -a_i the two add to a_i . (V_i - V_j) <= b_i + b_j.
    assert Ai[0] == pytest.approx(-Aj[0])
    assert bi[0] + bj[0] == pytest.approx(params.gamma * hi[0])  # the full barrier condition


def test_robots_not_heard_of_and_fallen_ones_get_the_whole_barrier():
    det = np.array([[ROBOT, 1, 2.0, 0, R], [ROBOT, 2, 0, 2.0, R], [FALLEN_ROBOT, 3, -2, 0, R]])
    s = sensed_from_detections(det, {1: np.array([0.5, 0.0])}, robot_share=0.5)
    assert s.share.tolist() == [0.5, 1.0, 1.0]
    assert s.velocities.tolist() == [[0.5, 0.0], [0.0, 0.0], [0.0, 0.0]]
    walls = sensed_walls(np.zeros(2), np.array([[3.0, -5, 3.0, 5]]), np.array([0.2]))
    assert walls.kinds.tolist() == [WALL] and walls.centres.tolist() == [[3.0, 0.0]]


def test_the_speed_bound_holds_when_the_barriers_allow_more():
    f = SafetyFilter(R, SafetyParams(v_max=1.0))
    res = f.filter(np.zeros(2), np.zeros(2), np.array([0.5, 3.0]), objects([[2.0, -0.2]], [0.5]))
    assert res.active and np.hypot(*res.V) <= 1.0 + 1e-9


def test_infeasible_sets_degrade_gracefully_and_never_raise():
    f = SafetyFilter(R)
    # Squeezed between two obstacles, inside both margins: no command meets both.
    squeeze = objects([[-1.05, 0.0], [1.05, 0.0]], [0.5, 0.5])
    res = f.filter(np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), squeeze)
    assert res.mode == "least_violation" and np.isfinite(res.V).all()
    assert abs(res.V[0]) < 1e-6  # the least violating: stay in the middle
    # An obstacle behind, a robot closing fast ahead: the robot barrier gets the slack.
    crowd = objects([[-1.15, 0.0], [1.3, 0.0]], [0.5, 0.5], [OBSTACLE, ROBOT], [[0, 0], [-1.5, 0]])
    res = f.filter(np.zeros(2), np.zeros(2), np.array([0.5, 0.0]), crowd)
    assert res.mode == "robot_slack"
    A, b, _ = barrier_rows(np.zeros(2), np.zeros(2), R, crowd, f.params)
    assert A[0] @ res.V <= b[0] + 1e-6  # the obstacle barrier is kept
    # Garbage in: a NaN command is treated as standing still, and filtered.
    res = f.filter(np.zeros(2), np.zeros(2), np.array([np.nan, 1.0]), objects([[3, 0]], [1]))
    assert np.isfinite(res.V).all()


def test_speed_interval_along_the_heading():
    A = np.array([[1.0, 0.0]])  # V_x <= 0.5
    b = np.array([0.5])
    lo, hi = speed_interval(A, b, 0.0)
    assert lo == -math.inf and hi == pytest.approx(0.5)
    lo, hi = speed_interval(A, b, math.pi / 3)
    assert hi == pytest.approx(1.0)  # along 60 degrees, s cos 60 <= 0.5
    assert speed_interval(A, b, math.pi / 2) == (-math.inf, math.inf)
    # Contradictory rows along this heading: the least violating speed.
    lo, hi = speed_interval(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-0.2, -0.2]), 0.0)
    assert lo == hi == pytest.approx(0.0)


def test_without_a_safe_speed_along_the_heading_the_hard_rows_come_first():
    # The jam of r6_11_dense_n8 (docs/safety.md round 15), along heading 0: a disc behind
    # (hard) asks v >= 0.03, a robot in front that takes its share (soft) v <= -0.55.
    A, b = [(-1.0, 0.0), (0.91, 0.41)], [-0.03, -0.5]
    v_all, _ = speed_interval(A, b, 0.0)  # every row alike: the least violation of both...
    assert v_all < -0.2  # ...backs into the disc
    assert speed_interval(A, b, 0.0, n_hard=1) == pytest.approx((0.03, 0.03))
    assert speed_interval(A, b, 0.0, n_hard=2) == (v_all, v_all)  # all hard: as before
    # The hard rows contradict each other: the least violation of them, the soft row aside.
    A2, b2 = [(1.0, 0.0), (-1.0, 0.0), (1.0, 0.0)], [-0.2, -0.2, -1.5]
    assert speed_interval(A2, b2, 0.0, n_hard=2) == pytest.approx((0.0, 0.0))


def test_a_robot_pressed_against_a_disc_by_another_keeps_the_discs_barrier():
    f = SafetyFilter(R)
    crowd = objects([[-1.15, 0.0], [1.3, 0.0]], [0.5, 0.5], [OBSTACLE, ROBOT], [[0, 0], [-1.5, 0]])
    res = f.filter(np.zeros(2), np.zeros(2), np.array([0.5, 0.0]), crowd)
    assert res.mode == "robot_slack" and res.shared == [False, True]
    rows, n_hard = res.binding_rows(f.params.v_max)
    assert n_hard == 1 and rows[0][:2] == pytest.approx(res.A[0])  # the disc's row first
    for heading in (0.0, 0.5, 1.2, -2.0):
        lo, hi = res.speed_interval(heading)
        along = np.array([math.cos(heading), math.sin(heading)])
        assert lo == hi and np.dot(res.A[0], lo * along) <= res.b[0] + 1e-9  # the disc's kept
        # Every row alike, the robot would back into the disc:
        v_all, _ = speed_interval(res.A, res.b, heading)
        assert np.dot(res.A[0], v_all * along) > res.b[0] + 0.1


def test_stopping_distance_bounds_the_balancing_robot():
    """The paper's robot told to stop from s m/s travels no more than D(s) (docs/safety.md)."""
    A, B = linear_model()
    Phi, Gam = zoh(A, B, 0.005)
    gain = 1 - math.exp(-0.005 / 0.2)
    params = SafetyParams()
    for s in (0.25, 0.5, 1.0, 1.5, 2.0):
        X = np.zeros(6)
        X[2] = s
        ref = X.copy()
        peak = 0.0
        for _ in range(int(8 / 0.005)):  # agents/agent.py _advance_reference with V = 0
            dv = (0.0 - ref[2]) * gain
            ref[2] += min(max(dv, -0.005), 0.005)
            ref[0] = min(max(ref[0] + ref[2] * 0.005, X[0] - 1), X[0] + 1)
            X = Phi @ X + Gam @ (PAPER_K @ (ref - X))
            peak = max(peak, X[0])
        D = float(stopping_distance(s, params.lag, params.decel))
        assert peak <= D + 0.02, s
        assert peak >= D - 0.35, s  # and not loose (at 2 m/s the p_window clamp helps)


def approach(speed, offset, heading_of_command, seconds=8.0):
    """One balancing robot cruising at ``speed`` at a 1 m obstacle, its command filtered."""
    A, B = linear_model()
    Ts = 0.005
    Phi, Gam = zoh(A, B, Ts)
    X = np.zeros(6)
    X[2] = speed
    ref = X.copy()
    psi_ref = 0.0
    pos = np.zeros(2)
    obs = np.array([[5.5, offset, 1.0]])  # surface 3.5 m ahead: sensed at 3.0 m
    f = SafetyFilter(R)
    contacts = ContactResolver([R])
    decay, gain = math.exp(-Ts / 0.3), 1 - math.exp(-Ts / 0.2)
    V, res, worst, hits = np.array([speed, 0.0]), None, np.inf, 0
    V_nom = speed * np.array([math.cos(heading_of_command), math.sin(heading_of_command)])
    for k in range(int(seconds / Ts)):
        h = np.array([math.cos(X[4]), math.sin(X[4])])
        if k % 10 == 0:
            seen = np.hypot(*(pos - obs[0, :2])) <= 3.5 + 1.0
            rows = np.array([[OBSTACLE, 0, *obs[0]]]) if seen else np.zeros((0, 5))
            res = f.filter(pos, X[2] * h, V_nom, sensed_from_detections(rows))
            V = np.array(res.V)
        psi_ref = heading_reference(V[0], V[1], ref[4], psi_ref, 1e-3)
        psi_f = psi_ref + (ref[4] - psi_ref) * decay
        ref[5], ref[4] = (psi_f - ref[4]) / Ts, psi_f
        lo, hi = res.speed_interval(X[4])
        dv = (min(max(V @ h, lo), hi) - ref[2]) * gain
        ref[2] += min(max(dv, -Ts), Ts)
        ref[0] = min(max(ref[0] + ref[2] * Ts, X[0] - 1), X[0] + 1)
        X0 = X
        X = Phi @ X + Gam @ (PAPER_K @ (ref - X))
        after = pos + 0.5 * Ts * (X0[2] * h + X[2] * np.array([math.cos(X[4]), math.sin(X[4])]))
        worst = min(worst, np.hypot(*(after - obs[0, :2])) - R - 1.0)
        c = contacts.resolve(pos[None], after[None], [X[4]], [X[2]], obs)
        pos, X[2], hits = c.positions[0], c.p_dot[0], hits + c.new_contacts
    return worst, hits


@pytest.mark.parametrize("speed", [1.0, 1.5, 2.0])
@pytest.mark.parametrize("offset, command", [(0.0, 0.0), (0.8, 0.0), (1.4, 0.3), (0.4, -0.6)])
def test_a_balancing_robot_driven_at_an_obstacle_never_touches_it(speed, offset, command):
    worst, hits = approach(speed, offset, command)
    assert hits == 0 and worst > 0.05
