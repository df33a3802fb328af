"""Contacts: robots stop at surfaces, slide along walls, never overlap; events are counted once."""

import math

import numpy as np
import pytest

from model.discrete import zoh
from model.robot import PAPER_K, RobotParams, linear_model
from plant.contacts import ContactResolver, pitch_rate_jump

DT = 0.005


def drive(resolver, pos, psi, speed, steps, obstacles=(), obstacle_velocities=None):
    """Kinematic robots driven at constant wheel speed; returns positions and all events."""
    pos = np.array(pos, float)
    psi = np.asarray(psi, float)
    v = np.asarray(speed, float).copy()
    events, p_dots = [], []
    for _ in range(steps):
        heading = np.stack([np.cos(psi), np.sin(psi)], axis=1)
        after = pos + DT * np.asarray(speed, float)[:, None] * heading  # the wheels keep driving
        res = resolver.resolve(pos, after, psi, speed, obstacles, obstacle_velocities)
        pos, v = res.positions, res.p_dot
        events += res.events
        p_dots.append(v)
    return pos, events, np.array(p_dots)


def test_a_robot_driven_straight_at_an_obstacle_stops_at_its_surface():
    r = ContactResolver([0.5])
    pos, events, p_dot = drive(r, [[0.0, 0.0]], [0.0], [1.0], 600, [[3.0, 0.0, 1.0]])
    assert pos[0] == pytest.approx([1.5, 0.0], abs=1e-9)  # touching, not inside
    new = [e for e in events if e.new]
    assert len(new) == 1 and new[0].other_kind == "obstacle" and new[0].other == 0
    assert new[0].approach_speed == pytest.approx(1.0)
    assert p_dot[-1, 0] == pytest.approx(0.0, abs=1e-12)  # head-on: no feasible wheel speed
    assert all(not e.new for e in events[1:])  # pressing on is one continuing contact


def test_two_robots_driven_at_each_other_do_not_overlap_and_share_the_push():
    r = ContactResolver([0.5, 0.5])
    pos, events, _ = drive(r, [[0.0, 0.0], [3.0, 0.0]], [0.0, math.pi], [1.0, 1.0], 600)
    assert np.hypot(*(pos[1] - pos[0])) == pytest.approx(1.0, abs=1e-9)
    assert pos[0, 0] + pos[1, 0] == pytest.approx(3.0)  # symmetric: they meet in the middle
    new = [e for e in events if e.new]
    assert len(new) == 1 and new[0].other_kind == "robot"
    assert new[0].approach_speed == pytest.approx(2.0)


def test_a_robot_slides_along_a_wall_it_is_driven_into_at_an_angle():
    angle = math.radians(30)  # 30 degrees into a wall along y = 1
    r = ContactResolver([0.5], walls=[[-10.0, 1.0, 50.0, 1.0]], thickness=0.0)
    pos, events, p_dot = drive(r, [[0.0, 0.0]], [angle], [1.0], 800)
    assert pos[0, 1] == pytest.approx(0.5, abs=1e-9)  # pressed against it, not through
    assert pos[0, 0] > 3.0  # and it kept moving along it
    assert sum(e.new for e in events) == 1
    # The wheels roll at the part of the tangential velocity along the heading.
    assert p_dot[-1, 0] == pytest.approx(math.cos(angle) ** 2)


def test_just_touching_and_moving_away_is_not_a_contact():
    r = ContactResolver([0.5])
    _, events, _ = drive(r, [[1.5, 0.0]], [math.pi], [1.0], 100, [[3.0, 0.0, 1.0]])
    assert events == []
    _, events, _ = drive(r, [[1.5, 0.0]], [math.pi / 2], [1.0], 100, [[3.0, 0.0, 1.0]])
    assert events == []  # tangentially away from a touching start


def test_release_and_a_second_collision_count_twice():
    r = ContactResolver([0.5], release=1e-3)
    obs = [[3.0, 0.0, 1.0]]
    drive(r, [[0.0, 0.0]], [0.0], [1.0], 400, obs)
    _, ev, _ = drive(r, [[1.5, 0.0]], [math.pi], [1.0], 50, obs)  # backs off 0.25 m
    assert not [e for e in ev if e.new] and not r.touching
    _, ev, _ = drive(r, [[1.25, 0.0]], [0.0], [1.0], 100, obs)
    assert sum(e.new for e in ev) == 1


def test_a_robot_pressed_into_a_corner_stays_out_of_both_walls():
    walls = [[0.0, 0.0, 5.0, 0.0], [5.0, 0.0, 5.0, 5.0]]  # a corner at (5, 0)
    r = ContactResolver([0.5], walls=walls, thickness=0.2)
    pos, events, _ = drive(r, [[2.0, 2.0]], [-math.pi / 4], [1.0], 1500)
    assert pos[0] == pytest.approx([4.4, 0.6], abs=1e-6)
    assert {e.other for e in events if e.new} == {0, 1}


def test_a_moving_obstacle_pushes_a_standing_robot():
    r = ContactResolver([0.5])
    pos = np.array([[0.0, 0.0]])
    obs = np.array([[-2.0, 0.0, 1.0]])
    events = []
    for _ in range(400):
        obs = obs + [[DT * 1.0, 0.0, 0.0]]
        res = r.resolve(pos, pos, [math.pi / 2], [0.0], obs, np.array([[1.0, 0.0]]))
        pos, events = res.positions, events + res.events
    assert np.hypot(*(pos[0] - obs[0, :2])) == pytest.approx(1.5, abs=1e-9)
    assert events[0].new and events[0].approach_speed == pytest.approx(1.0)


def test_a_fallen_robot_is_not_pushed():
    r = ContactResolver([0.5, 0.5])
    res = r.resolve(
        [[0.0, 0.0], [1.2, 0.0]],
        [[0.0, 0.0], [0.9, 0.0]],
        [0.0, math.pi],
        [0.0, 1.0],
        immovable=[True, False],
    )
    assert res.positions[0].tolist() == [0.0, 0.0]
    assert res.positions[1] == pytest.approx([1.0, 0.0])


def test_a_long_step_cannot_tunnel_through_a_thin_wall():
    r = ContactResolver([0.5], walls=[[1.0, -5.0, 1.0, 5.0]])
    res = r.resolve([[0.0, 0.0]], [[3.0, 0.0]], [0.0], [1.0])
    assert res.positions[0, 0] == pytest.approx(0.5)


def test_corrected_speed_and_wheel_travel_are_consistent():
    r = ContactResolver([0.5])
    before, after = np.array([[1.49, 0.0]]), np.array([[1.52, 0.0]])
    res = r.resolve(before, after, [0.0], [1.0], [[3.0, 0.0, 1.0]])
    assert res.positions[0, 0] == pytest.approx(1.5)
    assert res.p_shift[0] == pytest.approx(-0.02)  # the wheels did not roll the last 2 cm
    assert res.p_dot[0] == 0.0


def test_pitch_rate_jump_is_zero_at_the_percussion_free_height():
    p = RobotParams()
    assert pitch_rate_jump(-1.0) == pytest.approx(0.0)
    assert pitch_rate_jump(-1.0, p.m * p.L / p.a) == pytest.approx(0.0, abs=1e-12)
    assert pitch_rate_jump(-1.0, 0.0) > 0  # stopped at the axle: the body tips forward


def test_a_balancing_robot_driven_into_an_obstacle_stops_at_it_and_stays_up():
    """Eq. 2 under the paper's LQR, its reference ramping at 1 m/s into an obstacle."""
    A, B = linear_model()
    Phi, Gam = zoh(A, B, DT)
    r = ContactResolver([0.5])
    X = np.zeros(6)
    ref = np.zeros(6)
    pos = np.zeros(2)
    obs = [[4.0, 0.0, 1.0]]
    tilt = 0.0
    for _ in range(int(12 / DT)):
        ref[2] = min(ref[2] + DT, 1.0)  # 1 m/s^2 up to 1 m/s
        ref[0] = min(max(ref[0] + ref[2] * DT, X[0] - 1.0), X[0] + 1.0)  # p_window
        X0 = X
        X = Phi @ X + Gam @ (PAPER_K @ (ref - X))
        after = pos + DT * 0.5 * (X0[2] + X[2]) * np.array([1.0, 0.0])
        res = r.resolve(pos[None], after[None], [0.0], [X[2]], obs)
        pos = res.positions[0]
        X[2] = res.p_dot[0]
        X[0] += res.p_shift[0]
        tilt = max(tilt, abs(X[1]))
    assert pos[0] == pytest.approx(2.5, abs=1e-6)
    assert tilt < math.radians(35)  # pushing on, it leans but does not fall
