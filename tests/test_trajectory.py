"""model.trajectory: waypoints with a speed per leg, rounded corners, what comes after the end."""

import math

import numpy as np
import pytest

from model.trajectory import GeometryError, Motion

SQUARE = [[0, 0], [10, 0], [10, 10], [0, 10]]


def sampled(m: Motion, t_end: float, dt: float = 1e-3) -> np.ndarray:
    return np.array([m.pose(t) for t in np.arange(0.0, t_end, dt)])


def test_each_leg_is_driven_at_its_speed():
    m = Motion.along(SQUARE, [1.0, 2.0, 0.5])
    assert m.end_time == pytest.approx(10 + 5 + 20)
    assert m.at(5.0) == pytest.approx((5.0, 0.0, 1.0, 0.0))
    assert m.at(12.5) == pytest.approx((10.0, 5.0, 0.0, 2.0))
    x, y, vx, vy, heading, rate = m.pose(25.0)
    assert (x, y, vx, vy) == pytest.approx((10 - 0.5 * 10, 10.0, -0.5, 0.0))
    assert heading == pytest.approx(math.pi) and rate == 0.0


def test_rounded_corners_make_the_path_smooth_and_keep_the_speeds():
    m = Motion.along(SQUARE, [1.0, 2.0, 1.0], corner_radius=2.0)
    P = sampled(m, m.end_time)
    speed = np.hypot(P[:, 2], P[:, 3])
    assert speed.min() >= 1.0 - 1e-9 and speed.max() <= 2.0 + 1e-9
    assert np.abs(np.diff(P[:, :2], axis=0)).max() <= 2.0 * 1e-3 + 1e-9  # no jump in position
    # The direction of motion turns continuously (C1): no jump in heading, bounded turn rate.
    jumps = np.abs((np.diff(P[:, 4]) + math.pi) % (2 * math.pi) - math.pi)
    assert jumps.max() < 2.0 / 2.0 * 1e-3 + 1e-6  # at most speed / radius per second
    assert np.abs(P[:, 5]).max() == pytest.approx(1.0)  # 2 m/s on a 2 m arc
    # The path cuts the corner: it passes radius (sqrt(2) - 1) inside the waypoint.
    d = np.hypot(P[:, 0] - 10.0, P[:, 1] - 0.0).min()
    assert d == pytest.approx(2.0 * (math.sqrt(2) - 1), abs=1e-3)
    x, y, *_ = m.pose(m.end_time)
    assert (x, y) == pytest.approx((0.0, 10.0))


def test_after_the_last_waypoint_stop_continue_loop_reverse():
    stop = Motion.along([[0, 0], [4, 0]], 2.0)
    assert stop.pose(10.0)[:4] == (4.0, 0.0, 0.0, 0.0)
    assert stop.pose(10.0)[4] == pytest.approx(0.0)  # it keeps the last leg's heading
    cont = Motion.along([[0, 0], [4, 0]], 2.0, then="continue")
    assert cont.at(10.0) == pytest.approx((20.0, 0.0, 2.0, 0.0))
    loop = Motion.along([[0, 0], [4, 0]], 2.0, then="loop")
    assert loop.at(3.0) == pytest.approx((2.0, 0.0, -2.0, 0.0))  # on its way back
    assert loop.at(5.0) == pytest.approx((2.0, 0.0, 2.0, 0.0))  # out again
    rev = Motion.along([[0, 0], [4, 0], [4, 4]], 1.0, then="reverse")
    assert rev.at(10.0)[:2] == pytest.approx((4.0, 2.0))  # back down the second leg


def test_before_it_starts_it_stands_at_its_start():
    m = Motion.constant([1.0, 2.0], [0.5, 0.0], t0=2.0)
    assert m.at(1.0) == (1.0, 2.0, 0.0, 0.0)
    assert m.at(4.0) == (2.0, 2.0, 0.5, 0.0)
    assert Motion.still([3.0, 4.0]).moving is False


def test_json_round_trip():
    for m in (Motion.along(SQUARE, [1.0, 2.0, 1.0], "loop", corner_radius=1.5),
              Motion.constant([1.0, 2.0], [0.0, -0.5])):  # fmt: skip
        back = Motion.from_dict(m.to_dict())
        for t in (0.0, 3.3, 17.0, 40.0):
            assert back.at(t) == pytest.approx(m.at(t))


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(corner_radius=8.0), "corner radius 8 m does not fit leg"),
        (dict(corner_radius=-1.0), "must be >= 0"),
        (dict(then="bounce"), "then must be one of stop, continue, loop, reverse"),
    ],
)
def test_bad_paths_are_one_line_errors(kwargs, message):
    with pytest.raises(GeometryError, match=message) as err:
        Motion.along(SQUARE, 1.0, **kwargs)
    assert "\n" not in str(err.value)


def test_a_u_turn_and_repeated_waypoints_are_left_sharp_not_refused():
    m = Motion.along([[0, 0], [5, 0], [5, 0], [0, 0]], 1.0, corner_radius=1.0)
    assert m.end_time == pytest.approx(10.0)
    assert m.at(7.0)[:2] == pytest.approx((3.0, 0.0))
