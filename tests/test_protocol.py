"""The formation protocol: Theorem 3.1's map, eq. 5, 6 and 8, formations."""

import numpy as np
import pytest

from agents.formations import (
    Formation,
    avoid_formation,
    circle,
    grid,
    hull_area,
    line,
    smallest_area,
    wedge,
)
from agents.graph import adjacency
from agents.protocol import (
    assign,
    assignment_cost,
    avoidance_term,
    consensus_term,
    heading_reference,
    lead_time,
    position_window,
    position_windows,
    reference_window,
    soft_unit,
    tracking_term,
)
from formation.scenario import load


def test_assignment_is_invariant_to_relabelling_robots():
    rng = np.random.default_rng(3)
    points = wedge(5, 4.0)
    for _ in range(20):
        P = rng.normal(scale=5.0, size=(5, 2))
        a = assign(P, points)
        perm = rng.permutation(5)
        b = assign(P[perm], points)
        np.testing.assert_array_equal(b, np.array(a)[perm])  # robot perm[k] keeps its point


def test_assignment_is_optimal_and_translation_invariant():
    rng = np.random.default_rng(4)
    points = line(4, 3.0)
    P = rng.normal(size=(4, 2)) * 4
    a = assign(P, points)
    from itertools import permutations

    best = min(assignment_cost(P, points, list(p)) for p in permutations(range(4)))
    assert assignment_cost(P, points, a) == pytest.approx(best)
    np.testing.assert_array_equal(assign(P + [100.0, -50.0], points), a)


def test_assignment_with_missing_robots_uses_distinct_points():
    a = assign(np.array([[0.0, 0.0], [5.0, 0.0]]), wedge(3, 4.0))
    assert len(set(a)) == 2


def test_u3_is_zero_outside_the_detection_range_and_pushes_away_inside():
    c = np.array([[0.0, 0.0]])
    r_ob, R = np.array([1.0]), np.array([3.5])
    assert avoidance_term(np.array([4.6, 0.0]), c, 0.5, r_ob, R, 10.0) == (0.0, 0.0)
    assert avoidance_term(np.array([0.0, -4.5]), c, 0.5, r_ob, R, 10.0) == (0.0, 0.0)
    for P in ([3.0, 0.0], [0.0, 2.0], [-1.7, 1.7]):
        P = np.array(P)
        u = np.array(avoidance_term(P, c, 0.5, r_ob, R, 10.0))
        assert u @ P > 0  # away from the obstacle
        assert abs(u[0] * P[1] - u[1] * P[0]) < 1e-9  # along the line of centres
    near = np.linalg.norm(avoidance_term(np.array([2.0, 0.0]), c, 0.5, r_ob, R, 1e9))
    far = np.linalg.norm(avoidance_term(np.array([4.0, 0.0]), c, 0.5, r_ob, R, 1e9))
    assert near > far > 0
    capped = avoidance_term(np.array([1.5001, 0.0]), c, 0.5, r_ob, R, 10.0)
    assert np.linalg.norm(capped) == pytest.approx(10.0)  # no overflow at contact


def test_u3_matches_minus_the_gradient_of_the_penalty():
    c, r, rob, R = np.array([0.3, -0.2]), 0.5, 1.0, 3.5

    def penalty(P):
        rho = np.sum((P - c) ** 2)
        phi = ((R + rob) ** 2 - rho) / (rho - (r + rob) ** 2)
        return np.exp(phi**2) - 1

    P = np.array([2.6, 1.1])
    h = 1e-6
    grad = np.array([(penalty(P + e) - penalty(P - e)) / (2 * h) for e in np.eye(2) * h])
    u = avoidance_term(P, c[None], r, np.array([rob]), np.array([R]), 1e9)
    np.testing.assert_allclose(u, -grad, rtol=1e-5)


def test_u1_and_u2_guard_the_vanishing_norm():
    assert soft_unit(0.0, 0.0, 0.5) == (0.0, 0.0)
    np.testing.assert_allclose(np.linalg.norm(soft_unit(3.0, 4.0, 0.5)), 1.0)
    np.testing.assert_allclose(tracking_term(np.zeros(2), np.array([0.1, 0.0]), 0.5), [0.2, 0.0])
    P_tilde = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]])
    u1 = consensus_term(0, P_tilde, np.array([0.0, 1.0, 1.0]), 0.5)
    np.testing.assert_allclose(u1, [1.0, 0.0])  # the coincident neighbour adds nothing
    u1_cut = consensus_term(0, P_tilde, np.array([0.0, 0.0, 1.0]), 0.5)
    np.testing.assert_allclose(u1_cut, [0.0, 0.0])  # a_ij = 0: no influence


def test_formations_and_their_areas():
    tri = wedge(3, 4.0, 120.0)
    assert np.allclose(tri.mean(axis=0), 0)
    d = np.linalg.norm(tri[1:] - tri[0], axis=1)
    np.testing.assert_allclose(d, [4.0, 4.0])
    v1, v2 = tri[1] - tri[0], tri[2] - tri[0]
    assert np.degrees(np.arccos(v1 @ v2 / 16.0)) == pytest.approx(120.0)
    assert hull_area(line(3, 3.0)) == 0.0
    assert hull_area(tri) == pytest.approx(0.5 * 16 * np.sin(np.radians(120)))
    for f in (circle, grid, line, wedge):
        pts = f(7, 2.0)
        assert pts.shape == (7, 2)
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(7) * 99
        assert dist.min() >= 2.0 - 1e-9
    forms = [Formation("triangle", "wedge", 4.0), Formation("line", "line", 3.0)]
    assert smallest_area(forms, 3) == 1


def test_auto_switches_the_papers_team_of_three_and_keeps_larger_teams_in_formation():
    forms = [Formation("triangle", "wedge", 4.0), Formation("line", "line", 3.0)]
    assert avoid_formation(forms, 0, "auto", 3) == 1  # the paper's rule (section 4)
    assert avoid_formation(forms, 0, "auto", 2) == 1
    assert avoid_formation(forms, 0, "auto", 4) == 0  # the reference: no switch
    assert avoid_formation(forms, 0, "auto", 8) == 0
    assert avoid_formation(forms, 0, "smallest", 8) == 1  # asked for explicitly
    assert avoid_formation(forms, 1, 0, 8) == 0  # a formation named in [switching]
    with pytest.raises(ValueError, match="switching.avoid"):
        avoid_formation(forms, 0, "triangle", 8)  # a name, not resolved to its index


def test_graphs():
    assert adjacency("complete", 3).sum() == 6
    ring = adjacency("ring", 5)
    assert np.all(ring.sum(axis=1) == 2) and np.all(ring == ring.T)
    assert adjacency("line", 4).sum() == 6
    with pytest.raises(ValueError, match="unknown graph"):
        adjacency("star", 3)


def test_heading_reference_faces_the_command_at_speed_and_backs_up_when_slow():
    assert heading_reference(0.0, 1.0, 0.0, 0.0, 1e-3) == pytest.approx(np.pi / 2)
    # Slow command behind the robot: back up, keep facing forward.
    assert heading_reference(-0.2, 0.0, 0.1, 0.1, 1e-3) == pytest.approx(0.0)
    # Unwrapped near the current heading.
    assert heading_reference(1.0, 0.0, 4 * np.pi + 0.1, 0.0, 1e-3) == pytest.approx(4 * np.pi)
    assert heading_reference(0.0, 0.0, 1.0, 0.7, 1e-3) == 0.7


def test_the_lead_time_is_the_wheel_rows_speed_over_position_gain():
    K = load("paper").agents[0].motion.K
    assert lead_time(K) == pytest.approx(K[0][2] / K[0][0]) == pytest.approx(1.92, abs=0.01)
    assert lead_time(np.zeros((2, 6))) == 0.0  # no position gain: no pull
    flipped = np.array(K, dtype=float)
    flipped[0][2] *= -1.0
    assert lead_time(flipped) == 0.0


def test_near_barriers_the_reference_window_holds_the_pull_to_speeds_the_filter_allows():
    # The pull drives the robot at about v_ref + (p_ref - p) / lead_s: near barriers that
    # speed is held within the filter's [lo, hi], as far as the window lets it.
    pp = load("paper").agents[0].protocol
    windows = position_windows(pp)
    assert windows == tuple(position_window(pp, free, turn)
                            for turn in (0.0, 4.0) for free in (False, True))  # fmt: skip
    w = pp.p_window
    full = (w, w)
    assert reference_window(windows, 0.0, False, False, -0.1, 0.1, 0.0, 2.0) == full  # not near
    assert reference_window(windows, 0.0, False, True, -2.0, 2.0, 0.0, 2.0) == full  # fast: safe
    assert reference_window(windows, 0.0, False, True, -0.1, 0.05, 0.0, 2.0) == (0.2, 0.1)
    # rolling at v_ref 0.3 where at most 0.1 is safe: p_ref 0.4-0.6 m behind p (it brakes)
    assert reference_window(windows, 0.0, False, True, 0.0, 0.1, 0.3, 2.0) == pytest.approx(
        (0.6, -0.4)
    )
    # faster than any pull the window allows: the window's bound nearest, full braking
    assert reference_window(windows, 0.0, False, True, 0.0, 0.0, 0.56, 1.92) == (w, -w)
    assert reference_window(windows, 0.0, False, True, 0.5, 0.6, 0.0, 2.0) == (-w, w)
    assert reference_window(windows, 0.0, False, True, -0.1, 0.05, 0.0, 0.0) == full  # no pull
    assert reference_window(windows, 0.0, False, True, 0.1, -0.1, 0.0, 2.0) == full  # lo > hi
    turning = reference_window(windows, 4.0, False, True, -2.0, 2.0, 0.0, 2.0)
    assert turning == (pp.p_window_turn, pp.p_window_turn)
