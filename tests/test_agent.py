"""One agent: formation switching timing, stale neighbours, membership, lost readings,
the target estimate of an uninformed robot."""

import math

import pytest

from agents.agent import RobotAgent
from bus.messages import Detected, NeighbourShare, SensorReading
from formation.scenario import load

ALL = frozenset({0, 1, 2})


def agent(i=0, **overrides):
    return RobotAgent(load("paper", overrides or None).agents[i])


def reading(tick, t, pos=(0.0, 0.0), detections=None, agent_id=0):
    state = (*pos, 0.0, 0.0, 1.0, 0.0, math.pi / 4, 0.0)
    det = () if detections is None else tuple(tuple(float(v) for v in row) for row in detections)
    return SensorReading(tick, t, agent_id, False, state, det)


def share(tick, t, j, pos, detecting=False, target=(0.0, 0.0, 0.0, 0.0), informed=True):
    return NeighbourShare(tick, t, j, pos, (0.0, 0.0), detecting, 0, False, target, informed)


def step(a, tick, members=ALL, **kw):
    Ts = a.cfg.control_period
    return a.step(tick, tick * Ts, reading(tick, tick * Ts, **kw), members)


def test_switches_to_the_line_on_detection_and_back_after_3_s():
    a = agent()
    every = a.cfg.formation_every
    Ts = a.cfg.control_period
    obstacle = [[Detected.OBSTACLE, 3, 3.0, 1.0, 1.0]]
    tick = 0
    for _ in range(5):
        step(a, tick)
        tick += every
    assert a.formation == a.cfg.reference_formation
    step(a, tick, detections=obstacle)
    t_detect = tick * Ts
    assert a.formation == a.cfg.avoid_formation
    assert a.switches[-1].t == pytest.approx(t_detect)
    tick += every
    while tick * Ts < t_detect + 3.0 - 1e-9:
        step(a, tick)
        assert a.formation == a.cfg.avoid_formation, tick * Ts
        tick += every
    step(a, tick)
    assert a.formation == a.cfg.reference_formation
    assert a.switches[-1].t == pytest.approx(t_detect + 3.0, abs=a.cfg.control_period * every)


def test_a_neighbours_detection_also_switches_and_robots_do_not():
    a = agent()
    robot_only = [[Detected.ROBOT, 1, 2.0, 0.0, 0.5]]
    step(a, 0, detections=robot_only)
    assert a.formation == a.cfg.reference_formation  # robots with a brain are not obstacles
    a.receive(share(0, 0.0, 1, (1.0, 1.0), detecting=True))
    step(a, a.cfg.formation_every)
    assert a.formation == a.cfg.avoid_formation


def test_a_robot_without_a_brain_is_an_obstacle():
    a = agent()
    step(a, 0, detections=[[Detected.INERT_ROBOT, 1, 2.0, 0.0, 0.5]])
    assert a.formation == a.cfg.avoid_formation
    assert math.hypot(*a.telemetry.u3) > 0  # and it is avoided with the detection radius


def test_silent_and_non_member_neighbours_are_left_out_without_stalling():
    a = agent()
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    a.receive(share(0, 0.0, 1, (-2.0, 0.0)))
    a.receive(share(0, 0.0, 2, (2.0, 0.0)))
    step(a, 0)
    assert a.telemetry.team == 3
    step(a, every, members=frozenset({0, 1}))  # robot 2 left the roster
    assert a.telemetry.team == 2
    late = int(2.0 / Ts) // every * every
    cmd, out = step(a, late)
    assert a.telemetry.team == 1  # 2 s without a share: left out, and the agent still commands
    assert all(math.isfinite(v) for v in cmd.torques) and out is not None


def test_older_shares_do_not_replace_newer_ones():
    a = agent()
    new = share(10, 0.5, 1, (1.0, 0.0))
    old = share(5, 0.25, 1, (9.0, 0.0))
    a.receive(new)
    a.receive(old)
    assert a.latest[1] is new


def test_without_any_reading_it_holds_and_shares_that_it_is_blind():
    a = agent()
    cmd, out = a.step(0, 0.0, None, ALL)
    assert cmd.hold and out is not None and out.blind
    b = agent(1)
    b.receive(out)
    assert 0 not in b.latest  # a blind share carries no position


def test_a_lost_reading_is_predicted_with_the_nominal_model():
    a = agent()
    Ts = a.cfg.control_period
    r0 = reading(0, 0.0)
    a.step(0, 0.0, r0, ALL)
    cmd, _ = a.step(1, Ts, r0, ALL)  # tick 1 without a reading of tick 1
    assert a.predicted_ticks == 1
    est = a._estimate
    # p_dot = 1 m/s along psi = 45 deg: the prediction moved the robot about Ts * 1 m/s.
    assert math.hypot(est[0], est[1]) == pytest.approx(Ts, rel=0.2)
    assert all(math.isfinite(v) for v in cmd.torques)


def test_an_uninformed_robot_learns_the_target_from_its_neighbours():
    a = agent(1, **{"target.informed": [0]})
    assert not a.cfg.informed
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    true = a.cfg.target
    for n in range(40):
        k = n * every
        t = k * Ts
        a.receive(share(k, t, 0, (0.0, 0.0), target=true.at(t), informed=True))
        a.step(k + every, (k + every) * Ts, reading(k + every, (k + every) * Ts, agent_id=1), ALL)
    t_end = 40 * every * Ts
    est, tr = a.telemetry.target, true.at(t_end)
    assert math.hypot(est[0] - tr[0], est[1] - tr[1]) < 0.05
    assert math.hypot(est[2] - tr[2], est[3] - tr[3]) < 0.01


def test_an_uninformed_robot_that_heard_nobody_holds_still():
    a = agent(1, **{"target.informed": [0]})
    step(a, 0, agent_id=1)
    assert a.telemetry.target == (0.0, 0.0, 0.0, 0.0)  # it forms around where it stands
