"""Ordered passage (agents/passage.py): trails, their loops, the follower's reference, and the
agent following its predecessor's trail in the line formation."""

import math

import pytest

from agents.agent import RobotAgent
from agents.passage import PassageParams, Trail, TrailFollower, point_at, predecessor, project
from bus.messages import Detected, NeighbourShare, SensorReading
from formation.scenario import load
from formation.scenario.sections import ScenarioError


def test_a_trail_keeps_points_a_step_apart_newest_last_with_their_arc_length():
    trail = Trail(min_step=0.1)
    for k, (x, y) in enumerate([(0, 0), (0.05, 0), (0.2, 0), (0.2, 0.3)]):
        trail.add(float(k), x, y)
    trail.add(2.5, 5.0, 5.0)  # older than the newest point: ignored
    assert [(x, y) for _, x, y, _ in trail.points] == [(0, 0), (0.2, 0), (0.2, 0.3)]
    assert trail.points[-1][3] == pytest.approx(0.5)


def test_a_loop_in_the_trail_is_cut_out():
    trail = Trail(min_step=0.1, loop_cut=0.5, loop_arc=2.0)
    # East 3 m, a 2 m detour north and back (a robot that went and came back), then on east.
    path = [(0.25 * k, 0.0) for k in range(13)]
    path += [(3.0, 0.25 * k) for k in range(1, 9)] + [(3.0, 2.0 - 0.25 * k) for k in range(1, 8)]
    path += [(3.0 + 0.25 * k, 0.3) for k in range(1, 5)]
    for k, (x, y) in enumerate(path):
        trail.add(0.1 * k, x, y)
    ys = [y for _, _, y, _ in trail.points]
    assert max(ys) < 0.5  # the excursion north is gone
    assert trail.cuts >= 1
    assert 4.0 <= trail.points[-1][3] <= 4.35  # about the short way (it went 8 m)
    s = [p[3] for p in trail.points]
    assert s == sorted(s)


def test_project_and_point_at_walk_the_polyline():
    path = [(0.0, 0.0, 0.0), (2.0, 0.0, 2.0), (2.0, 2.0, 4.0)]
    d, s = project(path, 3.0, 1.0, -math.inf)
    assert (d, s) == (pytest.approx(1.0), pytest.approx(3.0))
    assert point_at(path, 3.0) == pytest.approx((2.0, 1.0))
    assert point_at(path, -1.0) == (0.0, 0.0) and point_at(path, 9.0) == (2.0, 2.0)
    # Never back onto a part of the trail before s_min.
    assert project(path, 0.5, 0.0, 2.5)[1] >= 2.0


def follower_on_an_l(position, pred_velocity=(1.0, 0.0), **params):
    """A predecessor that drove north 4 m then east 4 m; it is now at (4, 4)."""
    f = TrailFollower(PassageParams(**params))
    pts = [(0.0, 0.1 * k) for k in range(41)] + [(0.1 * k, 4.0) for k in range(1, 41)]
    for k, p in enumerate(pts):
        f.hear(0.1 * k, {7: (0.1 * k, p, pred_velocity, False)})
    return f, f.reference(position, 7, (4.0, 4.0), pred_velocity, 3.0)


def test_a_follower_aims_along_the_trail_not_at_its_predecessor():
    _, ref = follower_on_an_l((0.0, 0.5))
    assert ref.aim == pytest.approx((0.0, 1.5))  # lookahead 1 m north along the trail
    # 4.5 m behind its point on the trail, but only 2.3 m too far in a straight line.
    assert ref.gap == pytest.approx(min(8.0 - 3.0 - 0.5, math.hypot(4.0, 3.5) - 3.0))
    assert ref.speed == pytest.approx(1.0 + 0.75)  # behind: the predecessor's speed + catch_up
    assert ref.offset == pytest.approx(0.0)


def test_a_follower_too_close_to_its_predecessor_waits_and_a_far_one_has_no_reference():
    _, ref = follower_on_an_l((3.0, 4.0))  # 1 m behind it on the trail
    assert ref.gap < 0 and ref.speed == 0.0
    _, ref = follower_on_an_l((2.5, 2.0), gap_gain=0.5)  # near the corner's inside
    assert ref.speed == pytest.approx(max(0.0, 1.0 + 0.5 * ref.gap))
    _, far = follower_on_an_l((30.0, -20.0))
    assert far is None


def test_the_predecessor_is_the_robot_on_the_point_in_front():
    assignment = {4: 2, 9: 0, 1: 1}
    assert predecessor(assignment, 4) == 1
    assert predecessor(assignment, 1) == 9
    assert predecessor(assignment, 9) is None
    assert predecessor({4: 2, 9: 0}, 4) is None  # point 1 is nobody's: no trail to follow


# -- in an agent ---------------------------------------------------------------------------
def agent(i=1, **overrides):
    return RobotAgent(load("paper", overrides or None).agents[i])


def run_past_an_l(a, steps=40):
    """Robot 1 stands at (0, 0) facing 45 deg; robot 0 drives from (0, 1) north to (0, 4), then
    east to (4, 4);
    robot 2 stands behind at (-3, -3). A far obstacle keeps the team in its line."""
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    far = ((float(Detected.OBSTACLE), 9.0, -10.0, 10.0, 0.5),)
    path = [(0.0, 1.0 + 0.2 * k) for k in range(16)] + [(0.2 * k, 4.0) for k in range(1, 21)]
    for k in range(steps + 1):
        tick, t = k * every, k * every * Ts
        x, y = path[min(k, len(path) - 1)]
        a.receive(NeighbourShare(tick, t, 0, (x, y), (0.0, 0.0), True, 1, False,
                                 (0.0, 0.0, 0.0, 0.0), True))  # fmt: skip
        a.receive(NeighbourShare(tick, t, 2, (-3.0, -3.0), (0.0, 0.0), False, 1, False,
                                 (0.0, 0.0, 0.0, 0.0), True))  # fmt: skip
        state = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.pi / 4, 0.0)
        a.step(tick, t, SensorReading(tick, t, 1, False, state, far), frozenset({0, 1, 2}))
    return a


def test_in_the_line_a_follower_drives_its_predecessors_trail_and_without_it_its_slot():
    a = run_past_an_l(agent(**{"protocol.passage": "trail"}))
    assert a.formation == a.cfg.avoid_formation
    assert predecessor(a.assignment, 1) == 0
    assert a.safe.nav_result.mode == "trail"
    Vx, Vy = a.telemetry.V_nom
    assert math.degrees(math.atan2(Vy, Vx)) == pytest.approx(90.0, abs=5.0)  # north, the trail
    b = run_past_an_l(agent())  # passage = "none": its slot, to the north-east
    assert b.safe.nav_result.mode != "trail"
    Vx, Vy = b.telemetry.V_nom
    assert abs(math.degrees(math.atan2(Vy, Vx)) - 90.0) > 20.0


def test_the_head_of_the_file_tracks_its_slot():
    a = run_past_an_l(agent(0, **{"protocol.passage": "trail"}))
    assert a.passage.following is None
    assert a.safe.nav_result.mode != "trail"


def test_passage_is_a_protocol_key_and_bad_values_are_refused():
    assert agent().cfg.protocol.passage == "none"
    a = agent(**{"protocol.passage": "trail", "protocol.trail.lookahead_m": 2.0})
    assert a.passage is not None and a.passage.params.lookahead == 2.0
    with pytest.raises(ScenarioError, match="passage: must be one of trail, none"):
        agent(**{"protocol.passage": "queue"})
    with pytest.raises(ScenarioError, match="trail"):
        agent(**{"protocol.trail.lookahead_m": 2.0})  # parameters of a follower that is off
    with pytest.raises(ScenarioError, match="lookahead_m"):
        agent(**{"protocol.passage": "trail", "protocol.trail.lookahead_m": -1.0})


def test_every_trail_key_reaches_the_follower_and_keep_s_forgets_old_trail_points():
    keys = {"lookahead_m": ("lookahead", 2.5), "gap_gain": ("gap_gain", 0.9),
            "catch_up_m_s": ("catch_up", 0.3), "max_offset_m": ("max_offset", 7.0),
            "keep_s": ("keep_s", 4.0)}  # fmt: skip
    over = {f"protocol.trail.{k}": v for k, (_, v) in keys.items()}
    a = agent(**{"protocol.passage": "trail", **over})
    assert a.passage is not None
    for _, (field_name, value) in keys.items():
        assert getattr(a.passage.params, field_name) == value
    follower = TrailFollower(PassageParams(keep_s=4.0))
    for k in range(10):  # one point a second, 1 m apart
        follower.hear(float(k), {0: (float(k), (float(k), 0.0), (1.0, 0.0), False)})
    assert [p[0] for p in follower.trails[0].points] == [5.0, 6.0, 7.0, 8.0, 9.0]
