"""No deadlock: the navigator's pieces (the team on hard scenes, in the real system:
tests/test_safe_scenes.py, experiments/scenes.py and docs/safety.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.directions import blocked_intervals, first_free, wall_chain
from agents.navigation import NavigationParams, Navigator, StallDetector
from agents.safety import ROBOT, Sensed

R_SELF = 0.5


def sensed(centres, radii, kinds=None, velocities=None, ids=None) -> Sensed:
    centres = np.asarray(centres, float).reshape(-1, 2)
    k = len(centres)
    return Sensed(
        centres,
        np.asarray(radii, float).reshape(k),
        np.zeros((k, 2)) if velocities is None else np.asarray(velocities, float).reshape(k, 2),
        np.zeros(k, int) if kinds is None else np.asarray(kinds, int),
        np.arange(k) if ids is None else np.asarray(ids, int),
        np.ones(k),
    )


# -- the pieces -----------------------------------------------------------------------------
def test_blocked_interval_of_a_disc_is_its_tangent_cone():
    iv, seen = blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 10.0)
    assert seen.tolist() == [True]
    assert iv[0, 0] == pytest.approx(0.0)
    assert iv[0, 1] == pytest.approx(math.asin(0.5))
    # Out of reach: no interval; partly in reach: narrower than the tangent cone.
    assert blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 1.5)[1][0] == 0
    iv, _ = blocked_intervals(np.zeros(2), np.array([[4.0, 0.0]]), np.array([2.0]), 3.0)
    assert 0 < iv[0, 1] < math.asin(0.5)
    # A ray of length 3 at the interval's edge just touches the disc.
    end = 3.0 * np.array([math.cos(iv[0, 1]), math.sin(iv[0, 1])])
    assert np.hypot(*(end - [4.0, 0.0])) == pytest.approx(2.0)


def test_first_free_turns_to_the_nearest_edge_on_the_chosen_side():
    iv = np.array([[0.0, 0.5], [0.8, 0.2]])  # a blocked cone ahead, another to the left
    d, turn = first_free(iv, 0.0, +1)
    assert d == pytest.approx(0.5) and turn == pytest.approx(0.5)  # gap between 0.5 and 0.6
    d, turn = first_free(iv, 0.0, -1)
    assert d == pytest.approx(-0.5) and turn == pytest.approx(0.5)
    d, _ = first_free(iv, 0.0, +1, inset=0.3)
    assert d == pytest.approx(0.55)  # half the 0.1 rad gap, not 0.3
    assert first_free(np.array([[0.0, math.pi]]), 0.0, 1) is None
    assert first_free(np.array([[0.0, 2.0], [math.pi, 1.5]]), 0.0, -1) is None  # boxed in
    assert first_free(iv, 2.0, 1) == (2.0, 0.0)  # free already


def test_wall_chain_covers_the_capsule():
    c, r, owner = wall_chain(np.array([[0.0, 0.0, 5.0, 0.0]]), np.array([0.6]))
    assert owner.tolist() == [0] * len(c)
    xs = np.linspace(0, 5, 101)
    gaps = np.min(np.hypot(xs[:, None] - c[None, :, 0], -c[None, :, 1]), axis=1)
    assert gaps.max() < 0.6 * 0.26  # every centre-line point well inside a disc


def test_navigator_leaves_a_clear_route_alone():
    nav = Navigator(0, R_SELF)
    V = np.array([1.0, 0.2])
    obj = sensed([[3.0, 4.0]], [1.0])  # off to the side
    res = nav.step(0.0, np.zeros(2), np.zeros(2), V, np.array([10.0, 0.0]), np.zeros(2), obj)
    assert res.mode == "direct" and list(res.V) == V.tolist()


def test_navigator_detours_round_a_blocking_obstacle_and_shares_its_side():
    nav = Navigator(0, R_SELF)
    obj = sensed([[3.0, 0.05]], [1.5], ids=[7])
    goal = np.array([10.0, 0.0])
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.array([1.0, 0.0]), obj)
    assert res.mode == "detour" and res.blocking == (0, 7)
    assert res.side == -1  # the centre is slightly left: turning right is shorter
    aim = math.atan2(res.V[1], res.V[0])
    tangent = math.asin((1.5 + R_SELF + 0.1) / math.hypot(3.0, 0.05))
    assert aim < -tangent + 0.05  # right of the inflated disc
    assert np.hypot(*res.V) == pytest.approx(1.75)  # the slot's speed + catch_up
    assert nav.share() == (0, 7, -1)
    # A neighbour that meets the same obstacle goes the same way, even if left is shorter.
    other = Navigator(1, R_SELF)
    obj2 = sensed([[3.0, -0.15]], [1.5], ids=[7])
    res2 = other.step(0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.ones(2), obj2)
    assert res2.side == 1  # alone, it would turn left
    other = Navigator(1, R_SELF)
    res2 = other.step(
        0.0, np.zeros(2), np.zeros(2), np.zeros(2), goal, np.ones(2), obj2, None, [nav.share()]
    )
    assert res2.side == -1


def test_navigator_keeps_its_side_until_the_route_is_clear_for_release_s():
    nav = Navigator(0, R_SELF, NavigationParams(release_s=1.0))
    block = sensed([[3.0, 0.0]], [1.5])
    ahead, aside = np.array([10.0, 0.0]), np.array([0.0, 10.0])  # behind it, clear of it
    z = np.zeros(2)
    assert nav.step(0.0, z, z, z, ahead, np.ones(2), block).side != 0
    side = nav.side
    # Out of sight, the obstacle is remembered: the route ahead is still blocked.
    assert nav.step(0.5, z, z, z, ahead, np.ones(2), Sensed.empty()).side == side
    up = np.array([0.0, 1.5])  # and the nominal command heads for it
    for t in (1.0, 1.9):  # the slot moves clear of it: the side holds for release_s
        assert nav.step(t, z, z, up, aside, np.ones(2), Sensed.empty()).side == side
    assert nav.step(2.1, z, z, up, aside, np.ones(2), Sensed.empty()).side == 0


def test_navigator_remembers_static_obstacles_for_memory_s_only():
    nav = Navigator(0, R_SELF, NavigationParams(memory_s=5.0))
    z, ahead = np.zeros(2), np.array([10.0, 0.0])
    nav.step(0.0, z, z, z, ahead, np.ones(2), sensed([[3.0, 0.0]], [1.5]))
    assert nav.step(4.0, z, z, z, ahead, np.ones(2), Sensed.empty()).blocking == (0, 0)
    nav.step(6.0, z, z, z, ahead, np.ones(2), Sensed.empty())
    assert nav.step(7.5, z, z, z, ahead, np.ones(2), Sensed.empty()).side == 0  # forgotten
    # A moving obstacle is not remembered where it was.
    nav = Navigator(0, R_SELF)
    nav.step(0.0, z, z, z, ahead, np.ones(2), sensed([[3.0, 0.0]], [1.5], velocities=[[0, 1.0]]))
    assert nav._discs == {}


def test_a_still_slot_inside_an_obstacle_is_waited_for_not_circled():
    nav = Navigator(0, R_SELF)
    obj = sensed([[4.0, 0.0]], [1.5])
    goal = np.array([4.5, 0.0])  # inside the obstacle
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), goal, np.zeros(2), obj)
    assert res.mode == "direct"
    res = nav.step(0.0, np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), goal, np.ones(2), obj)
    assert res.mode == "detour"  # a slot moving through it: go round


def test_pass_rule_steers_right_of_an_oncoming_robot_only():
    nav = Navigator(0, R_SELF)
    other = sensed([[2.0, 0.0]], [0.5], kinds=[ROBOT], velocities=[[-1.0, 0.0]])
    res = nav.step(
        0.0,
        np.zeros(2),
        np.array([1.0, 0.0]),
        np.array([1.0, 0.0]),
        np.array([10.0, 0]),
        np.ones(2),
        other,
    )
    assert res.V[1] < -0.1  # to the right
    ahead = sensed([[2.0, 0.0]], [0.5], kinds=[ROBOT], velocities=[[1.0, 0.0]])
    res = nav.step(
        0.0,
        np.zeros(2),
        np.array([1.0, 0.0]),
        np.array([1.0, 0.0]),
        np.array([10.0, 0]),
        np.ones(2),
        ahead,
    )
    assert list(res.V) == [1.0, 0.0]  # a robot ahead going the same way is no reason


def test_stall_detector_flags_a_robot_that_sits_far_from_its_slot():
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):  # 3 s sitting 5 m from its slot
        stalled = det.update(0.05 * k, np.array([0.0, 0.01 * (k % 2)]), 5.0)
    assert stalled and len(det.stalls) == 1 and det.stalls[0].robot == 3
    assert det.stalls[0].t == pytest.approx(2.0)
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):  # in its slot, or moving towards it: no stall
        assert not det.update(0.05 * k, np.zeros(2), 0.2)
    det = StallDetector(3, NavigationParams(stall_window_s=2.0))
    for k in range(60):
        assert not det.update(0.05 * k, np.array([0.05 * k, 0.0]), 5.0 - 0.05 * k)


def test_the_quick_look_never_misses_what_the_gap_search_would_see():
    """Conservative: where the float pre-check says "route clear, nothing in reach", the
    full search agrees (so skipping it changes nothing), on random fields."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        nav = Navigator(0, R_SELF)
        k = int(rng.integers(1, 6))
        obj = sensed(rng.uniform(-8, 8, (k, 2)), rng.uniform(0.3, 1.5, k))
        p, goal = rng.uniform(-8, 8, 2), rng.uniform(-8, 8, 2)
        nav._remember(0.0, obj.rows(), None)
        maybe, near = nav._quick_look(*p, *goal, float(np.hypot(*(goal - p))), obj.rows())
        intervals, blockers = nav._blocking(p, goal, (0.0, 0.0), obj.rows())
        if not maybe:
            assert blockers == []
        if not near and not maybe:
            assert len(intervals) == 0


def test_a_detour_that_has_turned_past_the_slots_direction_starts_again_from_it():
    """The rotating ray never starts on the far side of the slot's direction: a robot whose
    last aim was the slot's direction, now blocked, turns on its side, not the other way
    (found in a dense field: it went round the whole field backwards)."""
    nav = Navigator(0, R_SELF, NavigationParams(hug_angle=0.8))  # past the cone's edge (0.56)
    z = np.zeros(2)
    block = sensed([[3.0, 0.0]], [1.0])
    goal = np.array([10.0, 0.0])
    nav.step(0.0, z, z, np.array([1.0, 0.0]), goal, np.ones(2), block)
    assert nav.side != 0
    side = nav.side
    nav._turned = 0.0  # as if it had been heading straight for the slot,
    nav._aim = -side * 0.02  # and the slot moved a little to its side
    res = nav.step(0.05, z, z, np.array([1.0, 0.0]), goal, np.ones(2), block)
    aim = math.atan2(res.V[1], res.V[0])
    assert side * aim > 0  # it turns on its own side of the obstacle


def test_a_held_up_robot_looks_through_the_gap_ahead_instead_of_turning_back():
    """A disc on the route and two more pairs 3-4 m out on both sides: no direction within a
    right angle of the slot's is free for 3 m (the long look turns back, 131 degrees), but
    the gap beside the first disc is free for 1.5 m. A robot that is held up takes it (a
    dense field's next gap); one still moving (1 m/s) keeps the long look (round a field)."""
    discs = [(2.0, 0.0), (1.8, 3.0), (-0.5, 3.6), (1.8, -3.0), (-0.5, -3.6)]
    objs = [(x, y, 0.8, 0.0, 0.0, 0, i, 1.0) for i, (x, y) in enumerate(discs)]

    def aim(v: float, flip_speed: float = 0.5) -> float:
        nav = Navigator(0, R_SELF, NavigationParams(flip_speed=flip_speed))
        for k in range(3):
            res = nav.step(10 + 0.05 * k, (0.0, 0.0), (v, 0.0), (0.3, 0.0), (6.0, 0.0),
                           (1.0, 0.0), objs)  # fmt: skip
        assert res.mode == "detour"
        return math.degrees(math.atan2(res.V[1], res.V[0]))

    assert 44 < abs(aim(0.0)) < 90  # beside the first disc, through the gap
    assert abs(aim(1.0)) > 90  # moving: the long look, round the outside
    assert abs(aim(0.0, flip_speed=0.0)) > 90  # the short look off: turned back
