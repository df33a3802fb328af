"""Planar geometry shared by brain and world: discs, walls, detection, moving objects."""

import math

import numpy as np
import pytest

from model.geometry import (
    WALL,
    GeometryError,
    Motion,
    Obstacles,
    as_discs,
    as_walls,
    clip_segments_to_disc,
    closest_on_segments,
    detect,
    disc_distances,
    visible_walls,
    wall_as_discs,
    wall_detection_rows,
    wall_distances,
)


def test_disc_distance_is_signed_with_outward_normals():
    d, n = disc_distances(
        np.array([[3.0, 4.0], [0.5, 0.0], [1.0, 1.0]]), np.array([[0, 0, 1.0], [1, 1, 0.5]])
    )
    assert d[0, 0] == pytest.approx(4.0) and n[0, 0] == pytest.approx([0.6, 0.8])
    assert d[1, 0] == pytest.approx(-0.5)  # inside: negative
    assert d[2, 1] == pytest.approx(-0.5) and n[2, 1].tolist() == [1.0, 0.0]  # at the centre


def test_closest_point_on_a_segment_clamps_to_its_ends():
    seg = np.array([[0.0, 0.0, 4.0, 0.0]])
    q, t = closest_on_segments(np.array([[2.0, 3.0], [-1.0, 1.0], [9.0, -2.0]]), seg)
    assert q[:, 0].tolist() == [[2.0, 0.0], [0.0, 0.0], [4.0, 0.0]]
    assert t[:, 0].tolist() == [0.5, 0.0, 1.0]


def test_wall_distance_is_the_capsule_distance_and_matches_brute_force():
    rng = np.random.default_rng(0)
    walls = np.array([[0.0, 0.0, 4.0, 2.0], [1.0, -1.0, 1.0, -1.0]])  # a segment and a point
    th = np.array([0.4, 0.0])
    P = rng.uniform(-3, 6, (200, 2))
    d, n, q = wall_distances(P, walls, th)
    s = np.linspace(0, 1, 4001)
    for k, (x1, y1, x2, y2) in enumerate(walls):
        pts = np.stack([x1 + s * (x2 - x1), y1 + s * (y2 - y1)], axis=1)
        brute = np.hypot(P[:, None, 0] - pts[None, :, 0], P[:, None, 1] - pts[None, :, 1]).min(
            axis=1
        )
        np.testing.assert_allclose(d[:, k], brute - th[k] / 2, atol=2e-3)
    # The normal is the distance's gradient: a small step along it adds that much distance.
    d2, _, _ = wall_distances(P + 1e-4 * n[:, 0], walls[:1], th[:1])
    np.testing.assert_allclose((d2[:, 0] - d[:, 0]) / 1e-4, 1.0, atol=1e-3)


def test_a_point_on_the_wall_gets_the_left_normal():
    _, n, _ = wall_distances(np.array([[1.0, 0.0]]), np.array([[0.0, 0.0, 2.0, 0.0]]), np.zeros(1))
    assert n[0, 0].tolist() == [0.0, 1.0]


def test_a_wall_seen_as_a_disc_for_u3_and_the_filter():
    discs, dist = wall_as_discs(
        np.array([2.0, 3.0]), np.array([[0.0, 0.0, 4.0, 0.0]]), np.array([0.2])
    )
    assert discs.tolist() == [[2.0, 0.0, 0.1]]  # closest point, half thickness
    assert dist[0] == pytest.approx(2.9)


def test_detection_uses_the_distance_to_the_surface():
    walls, th = as_walls([[5.0, -10.0, 5.0, 10.0]], 0.2)
    rows = wall_detection_rows(np.array([1.5, 2.0]), 3.5, walls, th)
    assert rows.tolist() == [[WALL, 0, 5.0, 2.0, 0.1]]  # surface 3.4 m away
    assert len(wall_detection_rows(np.array([1.3, 2.0]), 3.5, walls, th)) == 0  # 3.6 m
    out = detect(np.array([[0.0, 0.0], [8.0, 0.0]]), 3.5, np.array([[3.0, 0.0, 1.0]]), walls, th)
    assert out[0][:, 0].tolist() == [0]  # obstacle surface 2 m away; the wall 4.9 m: no
    np.testing.assert_allclose(out[1], [[WALL, 0, 5.0, 0.0, 0.1]])  # wall 2.9 m, obstacle 4 m


def test_visible_walls_are_clipped_to_the_detection_disc():
    walls, th = as_walls([[0.0, -10.0, 0.0, 10.0], [20.0, 0.0, 30.0, 0.0]], 0.0)
    vis = visible_walls(np.array([2.0, 0.0]), 3.5, walls, th)
    assert vis.shape == (1, 6) and vis[0, 0] == 0
    half = math.sqrt(3.5**2 - 2.0**2)
    np.testing.assert_allclose(vis[0, 1:5], [0.0, -half, 0.0, half])
    clipped, inside = clip_segments_to_disc(np.array([[0.0, 0.0, 1.0, 0.0]]), np.zeros(2), 5.0)
    assert inside[0] and clipped[0].tolist() == [0.0, 0.0, 1.0, 0.0]  # wholly inside: as it is


def test_motion_at_constant_velocity_and_along_waypoints():
    m = Motion.constant([1.0, 2.0], [0.5, 0.0], t0=2.0)
    assert m.state(1.0)[0].tolist() == [1.0, 2.0]  # not started
    p, v = m.state(4.0)
    assert p.tolist() == [2.0, 2.0] and v.tolist() == [0.5, 0.0]
    w = Motion.along([[0, 0], [4, 0], [4, 3]], [2.0, 1.0])
    assert w.state(1.0)[0].tolist() == [2.0, 0.0]
    p, v = w.state(3.0)  # 2 s on the first leg, then 1 s at 1 m/s up the second
    assert p.tolist() == [4.0, 1.0] and v.tolist() == [0.0, 1.0]
    assert w.end_time == pytest.approx(5.0)
    assert w.state(9.0)[0].tolist() == [4.0, 3.0] and w.state(9.0)[1].tolist() == [0.0, 0.0]


def test_motion_loops_and_reverses():
    loop = Motion.along([[0, 0], [2, 0]], 1.0, then="loop")  # there and back is the loop
    assert loop.state(3.0)[0].tolist() == [1.0, 0.0] and loop.state(3.0)[1].tolist() == [-1.0, 0.0]
    assert loop.state(4.5)[0].tolist() == pytest.approx([0.5, 0.0])
    rev = Motion.along([[0, 0], [1, 0], [1, 1]], 1.0, then="reverse")
    assert rev.state(3.0)[0].tolist() == [1.0, 0.0]  # back down the second leg
    assert rev.end_time == math.inf


def test_obstacles_give_discs_and_velocities_at_any_time():
    obs = Obstacles(
        np.array([1.0, 0.5]),
        (Motion.still([0.0, 0.0]), Motion.constant([5.0, 0.0], [0.0, 1.0])),
    )
    discs, vel = obs.at(2.0)
    assert discs.tolist() == [[0.0, 0.0, 1.0], [5.0, 2.0, 0.5]]
    assert vel.tolist() == [[0.0, 0.0], [0.0, 1.0]]
    assert obs.moving.tolist() == [False, True]
    fixed = Obstacles.fixed([[1.0, 2.0, 3.0]])
    assert fixed.at(10.0)[0].tolist() == [[1.0, 2.0, 3.0]]


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: as_discs([[0, 0]]), "obstacles: need rows [x, y, radius]"),
        (lambda: as_discs([[0, 0, -1]]), "radius must be >= 0"),
        (lambda: as_walls([[0, 0, 1]]), "walls: need rows"),
        (lambda: as_walls([[0, 0, 1, 1]], -0.1), "thickness must be >= 0"),
        (lambda: Motion.along([[0, 0]], 1.0), "at least two"),
        (lambda: Motion.along([[0, 0], [1, 0]], [1.0, 2.0]), "one per leg"),
        (lambda: Motion.along([[0, 0], [1, 0]], 0.0), "must be > 0"),
        (
            lambda: Motion.along([[0, 0], [1, 0]], 1.0, then="bounce"),
            "stop, continue, loop, reverse",
        ),
        (lambda: Motion.along([[1, 1], [1, 1]], 1.0), "all the same point"),
        (lambda: Motion.constant([0, 0], [1, float("nan")]), "velocity"),
    ],
)
def test_bad_scene_input_gets_a_one_line_error(call, message):
    with pytest.raises(GeometryError, match=message.replace("[", r"\[").replace("]", r"\]")) as err:
        call()
    assert "\n" not in str(err.value)
