"""One agent: formation switching timing, stale neighbours, no stall."""

import numpy as np
import pytest

from agents.agent import RobotAgent
from bus.messages import NeighbourShare, SensorReading
from formation.scenario import load


def agent(i=0):
    return RobotAgent(load("paper").agents[i])


def reading(tick, t, pos=(0.0, 0.0), detections=None):
    state = np.array([*pos, 0, 0, 1.0, 0, np.pi / 4, 0])
    det = np.zeros((0, 5)) if detections is None else np.array(detections, dtype=float)
    return SensorReading(tick, t, 0, False, state, det)


def test_switches_to_the_line_on_detection_and_back_after_3_s():
    a = agent()
    every = a.cfg.formation_every
    Ts = a.cfg.control_period
    obstacle = [[0, 3, 3.0, 1.0, 1.0]]
    tick = 0
    for _ in range(5):
        a.step(reading(tick, tick * Ts))
        tick += every
    assert a.formation == a.cfg.reference_formation
    a.step(reading(tick, tick * Ts, detections=obstacle))
    t_detect = tick * Ts
    assert a.formation == a.cfg.avoid_formation
    assert a.switches[-1].t == pytest.approx(t_detect)
    tick += every
    while tick * Ts < t_detect + 3.0 - 1e-9:
        a.step(reading(tick, tick * Ts))
        assert a.formation == a.cfg.avoid_formation, tick * Ts
        tick += every
    a.step(reading(tick, tick * Ts))
    assert a.formation == a.cfg.reference_formation
    assert a.switches[-1].t == pytest.approx(t_detect + 3.0, abs=a.cfg.control_period * every)


def test_a_neighbours_detection_also_switches_and_robots_do_not():
    a = agent()
    robot_only = [[1, 1, 2.0, 0.0, 0.5]]
    a.step(reading(0, 0.0, detections=robot_only))
    assert a.formation == a.cfg.reference_formation  # other robots are not obstacles
    share = NeighbourShare(0, 0.0, 1, np.array([1.0, 1.0]), np.zeros(2), True, 1, False)
    a.receive(share)
    every = a.cfg.formation_every
    a.step(reading(every, every * a.cfg.control_period))
    assert a.formation == a.cfg.avoid_formation


def test_silent_neighbour_is_dropped_without_stalling():
    a = agent()
    every, Ts = a.cfg.formation_every, a.cfg.control_period
    a.receive(NeighbourShare(0, 0.0, 1, np.array([-2.0, 0.0]), np.zeros(2), False, 0, False))
    a.step(reading(0, 0.0))
    ids, _, _ = a._team_view(reading(0, 0.0))
    assert ids == [0, 1]
    late = int(2.0 / Ts) // every * every
    cmd, share = a.step(reading(late, late * Ts))
    ids, _, _ = a._team_view(reading(late, late * Ts))
    assert ids == [0]  # 2 s without a share: left out, and the agent still commands
    assert np.all(np.isfinite(cmd.torques)) and share is not None


def test_older_shares_do_not_replace_newer_ones():
    a = agent()
    new = NeighbourShare(10, 0.5, 1, np.array([1.0, 0.0]), np.zeros(2), False, 0, False)
    old = NeighbourShare(5, 0.25, 1, np.array([9.0, 0.0]), np.zeros(2), False, 0, False)
    a.receive(new)
    a.receive(old)
    assert a.latest[1] is new
