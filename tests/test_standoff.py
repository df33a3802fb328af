"""agents/standoff.py: two robots stopped face to face, each pushing into the other, and the
one that gives way."""

from __future__ import annotations

import math

import pytest

from agents.safety import OBSTACLE, ROBOT
from agents.standoff import Standoff, StandoffParams

R = 0.5
PERIOD = 0.05


def robot(x, y, rid, v=(0.0, 0.0)):
    return (x, y, R, v[0], v[1], ROBOT, rid, 0.5)


def run(standoff, p, V, goal, objs, seconds, v_self=(0.0, 0.0)):
    """``standoff.step`` once per protocol period for ``seconds``: the commands it returned."""
    return [standoff.step(k * PERIOD, p, v_self, V, goal, objs)
            for k in range(round(seconds / PERIOD))]  # fmt: skip


def test_a_pair_pushing_into_each_other_gives_way_after_hold_s():
    """Robot 5 at the origin pushes east into robot 2 (0.2 m clearance: its detour leads
    through it), robot 2 pushes west into robot 5. Robot 5's slot is west, so moving away
    from robot 2 brings it closer: it gives way, after hold_s, at give_way_speed, away from
    robot 2. Robot 2's slot is beyond robot 5 and its id is the lower: it keeps its
    command (for the 2 hold_s after which it would give way to a robot 5 still standing)."""
    params = StandoffParams()
    a, b = Standoff(5, R, params), Standoff(2, R, params)
    out_a = run(a, (0.0, 0.0), (0.8, 0.0), (-10.0, 0.0), [robot(1.2, 0.0, 2)], 3.0)
    out_b = run(b, (1.2, 0.0), (-0.8, 0.0), (-10.0, 0.0), [robot(0.0, 0.0, 5)], 2 * params.hold_s)
    held = round(params.hold_s / PERIOD)
    assert all(V == (0.8, 0.0) for V in out_a[:held])
    assert all(V == pytest.approx((-params.give_way_speed, 0.0)) for V in out_a[held:])
    assert a.count == 1 and a.acting
    assert all(V == (-0.8, 0.0) for V in out_b) and b.count == 0


def test_when_neither_gains_by_it_the_higher_id_gives_way():
    """Both slots lie beyond the other robot: only robot 3 (the higher id) gives way."""
    a, b = Standoff(2, R), Standoff(3, R)
    out_a = run(a, (0.0, 0.0), (0.8, 0.0), (10.0, 0.0), [robot(1.2, 0.0, 3)], 2.0)
    out_b = run(b, (1.2, 0.0), (-0.8, 0.0), (-10.0, 0.0), [robot(0.0, 0.0, 2)], 2.0)
    assert a.count == 0 and all(V == (0.8, 0.0) for V in out_a)
    assert b.count == 1 and out_b[-1] == pytest.approx((0.5, 0.0))


def test_a_standoff_the_other_does_not_see_ends_after_twice_hold_s():
    """Robot 0 (the lower id, its slot beyond robot 2) pushes into robot 2, which stands:
    robot 2's own command points past robot 0 (traced in r16_08_dense_n8), so robot 2 never
    sees the standoff and never gives way. Robot 0 waits hold_s for it, then another hold_s,
    and gives way itself."""
    params = StandoffParams()
    s = Standoff(0, R, params)
    out = run(s, (0.0, 0.0), (0.8, 0.0), (10.0, 0.0), [robot(1.2, 0.0, 2)], 3.0)
    held = round(2 * params.hold_s / PERIOD)
    assert all(V == (0.8, 0.0) for V in out[:held])
    assert out[held] == pytest.approx((-params.give_way_speed, 0.0))
    assert s.count == 1


@pytest.mark.parametrize(
    "case",
    ["other_moving", "self_moving", "command_aside", "far", "obstacle", "slow_command"],
)
def test_no_standoff_no_change(case):
    """The command is handed on unchanged unless every condition holds."""
    objs = [robot(1.2, 0.0, 1)]
    V, v_self = (0.8, 0.0), (0.0, 0.0)
    if case == "other_moving":
        objs = [robot(1.2, 0.0, 1, v=(0.0, 0.3))]
    elif case == "self_moving":
        v_self = (0.3, 0.0)
    elif case == "command_aside":  # 70 deg off the other robot
        V = (0.8 * math.cos(1.22), 0.8 * math.sin(1.22))
    elif case == "far":
        objs = [robot(1.5, 0.0, 1)]  # 0.5 m clearance > range_m
    elif case == "obstacle":
        objs = [(1.2, 0.0, R, 0.0, 0.0, OBSTACLE, 1, 1.0)]
    elif case == "slow_command":
        V = (0.05, 0.0)
    s = Standoff(5, R)
    assert all(out == V for out in run(s, (0.0, 0.0), V, (-10.0, 0.0), objs, 3.0, v_self))
    assert s.count == 0 and not s.acting


def test_the_move_ends_after_give_way_s_and_a_new_one_waits_hold_s():
    params = StandoffParams(hold_s=0.5, give_way_s=1.0)
    s = Standoff(1, R, params)
    out = run(s, (0.0, 0.0), (0.8, 0.0), (-10.0, 0.0), [robot(1.2, 0.0, 0)], 4.0)
    moving = [V != (0.8, 0.0) for V in out]
    # hold 0.5 s, give way 1 s, hold 0.5 s again, give way 1 s, ...
    assert moving[:10] == [False] * 10
    assert moving[10:30] == [True] * 20
    assert moving[30:40] == [False] * 10
    assert moving[40:60] == [True] * 20
    assert moving[60:70] == [False] * 10
    assert s.count == 3  # the third began at 3.5 s


def test_the_move_stops_once_clear_of_the_other_robot():
    s = Standoff(1, R, StandoffParams(hold_s=0.1, give_way_s=5.0))
    run(s, (0.0, 0.0), (0.8, 0.0), (-10.0, 0.0), [robot(1.2, 0.0, 0)], 0.2)
    assert s.acting
    # 1 m away now (clearance 0.9 m > range_m + 0.5): the navigator's command again
    assert s.step(0.25, (0.0, 0.0), (0.0, 0.0), (0.8, 0.0), (-10.0, 0.0),
                  [robot(2.0, 0.0, 0)]) == (0.8, 0.0)  # fmt: skip
    assert not s.acting


@pytest.mark.parametrize("key", ["range_m", "speed", "hold_s", "give_way_s", "give_way_speed"])
def test_parameters_must_be_positive(key):
    with pytest.raises(ValueError, match=f"standoff.{key}"):
        StandoffParams(**{key: 0.0})
