"""The grid route (agents/route.py) and the navigator's use of it (``[protocol.gap] route``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.navigation import NavigationParams, Navigator
from agents.route import RouteFollower, free_cells, grid_route, route_direction, route_obstacles
from formation.scenario import load
from formation.scenario.sections import ScenarioError

R_SELF = 0.5
GROW = R_SELF + 0.05  # the robot's radius and half the filter's clearance, as the navigator


def _clear_of(path: np.ndarray, centres, radii) -> float:
    """The smallest margin of the path's points outside the discs (m)."""
    c, r = np.asarray(centres, float), np.asarray(radii, float)
    d = np.hypot(path[:, None, 0] - c[None, :, 0], path[:, None, 1] - c[None, :, 1])
    return float((d - r[None, :]).min())


def test_free_cells_are_the_cells_outside_every_disc():
    free = free_cells((-1.0, -1.0), 21, 0.1, np.array([[0.0, 0.0]]), np.array([0.5 + 1e-9]))
    xs = -1.0 + 0.1 * np.arange(21)
    inside = np.hypot(xs[:, None], xs[None, :]) <= 0.5 + 1e-9
    assert (free == ~inside).all()
    assert not free[10, 10] and free[0, 0]


def test_a_route_leaves_a_pocket_through_the_gap_between_two_discs():
    """A pocket between three discs (r 0.8 m, surfaces 1.6 m apart, a staggered field's): the
    straight line to the slot meets a disc, the route goes through a gap and stays outside
    every inflated disc, and its first direction is the gap's, not the line's."""
    discs = [(-1.0, 1.6), (-1.0, -1.6), (-3.77, 0.0)]  # the pocket's back is open (+x)
    radii = [0.8 + GROW] * 3
    path = grid_route((-1.8, 0.0), (-20.0, 0.0), np.array(discs), np.array(radii))
    assert path is not None and len(path) > 10
    assert path[0] == pytest.approx((-1.8, 0.0))
    assert _clear_of(path[1:], discs, radii) > 0.0
    # It leaves through one of the two gaps beside the disc in front (at +-0.8 m): which one
    # is the grid's tie.
    heading = math.degrees(route_direction(path, 1.0))
    assert 100 < abs(heading) < 170
    assert path[-1][0] < -5.0  # and it ends far beyond the pocket, towards the slot


def test_a_route_goes_round_a_wall_of_discs_rather_than_nowhere():
    discs = np.array([(2.0, y) for y in np.arange(-3.0, 3.01, 0.5)])  # a wall 6 m long
    radii = np.full(len(discs), 0.3 + GROW)
    path = grid_route((0.0, 0.0), (5.0, 0.0), discs, radii)
    assert path is not None
    assert abs(path[:, 1]).max() > 3.0  # round an end of the wall
    assert _clear_of(path[1:], discs, radii) > 0.0
    assert np.hypot(*(path[-1] - (5.0, 0.0))) <= 0.5  # the slot is inside the grid: it ends there


def test_no_route_out_of_a_closed_ring():
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.column_stack([2.0 * np.cos(angles), 2.0 * np.sin(angles)])
    assert grid_route((0.0, 0.0), (10.0, 0.0), ring, np.full(24, 0.6)) is None


def test_the_start_is_free_for_a_robot_held_at_the_margin():
    """A robot its filter holds at the inflated boundary of a disc still gets a route away."""
    path = grid_route((1.349, 0.0), (-5.0, 0.0), np.array([[0.0, 0.0]]), np.array([1.35]))
    assert path is not None and len(path) > 2


def _run(params: NavigationParams, ticks: int) -> list[str]:
    """A robot sitting still behind a disc on its route, two more pairs of discs 3-4 m out
    on both sides (tests/test_navigation.py's held-up robot), for ``ticks`` protocol ticks."""
    discs = [(2.0, 0.0), (1.8, 3.0), (-0.5, 3.6), (1.8, -3.0), (-0.5, -3.6)]
    objs = [(x, y, 0.8, 0.0, 0.0, 0, i, 1.0) for i, (x, y) in enumerate(discs)]
    nav = Navigator(0, R_SELF, params)
    modes = []
    for k in range(ticks):
        res = nav.step(10 + 0.05 * k, (0.0, 0.0), (0.0, 0.0), (0.3, 0.0), (6.0, 0.0),
                       (1.0, 0.0), objs)  # fmt: skip
        modes.append(res.mode)
        if res.mode == "route":
            heading = math.degrees(math.atan2(res.V[1], res.V[0]))
            assert 20 < abs(heading) < 110  # beside the disc in front, not back
    return modes


def test_a_stalled_robot_follows_a_route_only_with_route_stalled():
    """Sitting still for longer than the stall window: with ``route = "stalled"`` the
    navigator hands the filter a route's direction from the stall on; with "boxed" (the
    default: the robot is not boxed in, a direction is free) and "none" it never does."""
    window = NavigationParams().stall_window_s
    ticks = int(window / 0.05) + 5
    routed = _run(NavigationParams(route="stalled"), ticks)
    assert "route" not in routed[: int(window / 0.05) - 1]  # not before it stalls
    assert routed[-1] == "route"
    assert "route" not in _run(NavigationParams(), ticks)
    assert "route" not in _run(NavigationParams(route="none"), ticks)


def test_route_params_are_checked():
    with pytest.raises(ValueError, match="navigation.route"):
        NavigationParams(route="astar")
    with pytest.raises(ValueError, match="route_cell: must be > 0"):
        NavigationParams(route_cell=0.0)
    with pytest.raises(ValueError, match="must be <= 150"):
        NavigationParams(route_window=50.0, route_cell=0.02)  # 25 million cells a plan


def test_scenario_keys_reach_the_navigator():
    gap = load("paper").agents[0].protocol.navigation_params
    assert gap.route == "boxed"  # docs/safety.md, round 6
    on = load("paper", {"protocol.gap.route": "stalled", "protocol.gap.route_hold_s": 5.0,
                        "protocol.gap.route_window_m": 8.0, "protocol.gap.route_cell_m": 0.2}
              ).agents[0].protocol  # fmt: skip
    p = on.navigation_params
    assert (p.route, p.route_hold_s, p.route_window, p.route_cell) == ("stalled", 5.0, 8.0, 0.2)


def test_a_bad_route_key_names_itself():
    with pytest.raises(
        ScenarioError, match="protocol.gap.route: must be one of boxed, stalled, none"
    ):
        load("paper", {"protocol.gap.route": "astar"})
    with pytest.raises(ScenarioError, match=r"protocol.gap.route_cell_m: route_window_m / "
                       r"route_cell_m must be <= 150, got 50 / 0.02"):  # fmt: skip
        load("paper", {"protocol.gap.route_window_m": 50.0, "protocol.gap.route_cell_m": 0.02})


def test_a_robot_boxed_in_a_pocket_follows_a_route_by_default():
    """A pocket between three discs of a staggered field (r 0.8 m, surfaces 1.6 m apart) with
    more discs behind each gap: every ray from the robot meets a disc within the short look,
    so the gap search has no direction (boxed in). By default (route = "boxed") it hands the
    filter a route's direction, a path clear of every disc on through the field; with
    "none" it leaves the nominal command to the filter."""
    discs = [(-1.0, 1.6), (-1.0, -1.6), (-3.77, 0.0), (1.77, 3.2), (1.77, -3.2), (-3.77, 3.2),
             (-3.77, -3.2), (1.77, 0.0)]  # fmt: skip
    objs = [(x, y, 0.8, 0.0, 0.0, 0, i, 1.0) for i, (x, y) in enumerate(discs)]

    def result(route: str):
        nav = Navigator(0, R_SELF, NavigationParams(route=route))
        res = nav.step(10.0, (0.0, 0.0), (0.0, 0.0), (-0.3, 0.0), (-10.0, 0.0), (-1.0, 0.0), objs)
        return res, nav

    res, nav = result("boxed")
    assert res.mode == "route"
    path = nav._router.path
    assert path is not None and path[-1][0] < -5.0  # on through the field, towards the slot
    assert _clear_of(path[1:], discs, [0.8 + GROW] * len(discs)) > 0.0
    off, _ = result("none")
    assert off.mode != "route" and off.V == pytest.approx((-0.3, 0.0))


def test_no_diagonal_step_cuts_a_corner():
    """Two discs touching at a corner of the grid (a ring whose discs barely overlap) let no
    route through the joint: a diagonal step needs both of its straight neighbours free."""
    angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    ring = np.column_stack([2.5 * np.cos(angles), 2.5 * np.sin(angles)])
    half_gap = 2.5 * math.sin(math.pi / 20)  # half the distance between neighbouring centres
    assert grid_route((0.0, 0.0), (10.0, 0.0), ring, np.full(20, half_gap * 1.002)) is None


def test_route_obstacles_add_the_robots_and_where_moving_obstacles_go():
    known = np.array([[5.0, 0.0]]), np.array([0.8 + 0.6])  # inflated by r + the clearance
    objs = [
        (0.0, 3.0, 0.5, 0.0, 0.0, 1, 7, 0.5),  # a robot
        (0.0, -3.0, 0.4, 1.0, 0.0, 0, 2, 1.0),  # an obstacle moving at 1 m/s along x
        (9.0, 9.0, 1.0, 0.0, 0.0, 0, 3, 1.0),
    ]  # a still one: the known discs have it
    centres, radii = route_obstacles(*known, objs, 0.5, 0.1, 2.0, (0.0, 0.0))
    assert centres[:2].tolist() == [[5.0, 0.0], [0.0, 3.0]]
    assert radii[:2] == pytest.approx([1.35, 1.05])  # r + r_self + clearance / 2
    chain = centres[2:]  # the path the obstacle sweeps in 2 s, from (0, -3) to (2, -3)
    assert chain[0].tolist() == [0.0, -3.0] and chain[-1].tolist() == [2.0, -3.0]
    assert (chain[:, 1] == -3.0).all() and radii[2:] == pytest.approx(0.95)
    assert np.diff(chain[:, 0]).max() <= 0.5 * 0.95 + 1e-9  # a capsule, no gap to cross
    empty = route_obstacles(np.zeros((0, 2)), np.zeros(0), objs[:1], 0.5, 0.1, 2.0, (0.0, 0.0))
    assert empty[0].tolist() == [[0.0, 3.0]]


def test_a_route_does_not_cross_the_path_a_fast_obstacle_sweeps():
    """An obstacle (r 0.4 m) crossing at 3 m/s between the robot and its slot: its ends now
    and in 2 s are 6 m apart, and the straight line to the slot runs between them."""
    objs = [(0.0, 3.0, 0.4, 0.0, -3.0, 0, 2, 1.0)]  # from (0, 3) down to (0, -3)
    here = (-3.0, 0.0)
    centres, radii = route_obstacles(np.zeros((0, 2)), np.zeros(0), objs, R_SELF, 0.1, 2.0, here)
    path = grid_route(here, (3.0, 0.0), centres, radii, half_width=6.0)
    assert path is not None
    assert (np.abs(path[:, 1]) > 3.0).any()  # round one end of the swept path
    assert _clear_of(path, [(0.0, y) for y in np.linspace(-3.0, 3.0, 61)], np.full(61, 0.9)) > 0


def _follower() -> RouteFollower:
    return RouteFollower(R_SELF, hold_s=3.0, half_width=6.0, cell=0.1)


WALL = np.array([(2.0, y) for y in np.arange(-3.0, 3.01, 0.5)]), np.full(13, 0.3 + GROW)


def test_a_route_is_planned_once_and_kept_while_it_is_clear():
    f = _follower()
    assert f.step(0.0, (0.0, 0.0), (5.0, 0.0), *WALL, trigger=False) is None  # not started
    first = f.step(0.0, (0.0, 0.0), (5.0, 0.0), *WALL, trigger=True)
    assert first is not None
    path = f.path
    # Moving along it, the same path is kept (its rest), not planned anew.
    there = tuple(path[5])
    f.step(0.05, there, (5.0, 0.0), *WALL, trigger=False)
    assert f.path is not None and np.array_equal(f.path, path[5:])


def test_a_route_is_planned_anew_when_blocked_or_left_and_ends_with_its_hold():
    f = _follower()
    f.step(0.0, (0.0, 0.0), (5.0, 0.0), *WALL, trigger=True)
    path = f.path
    # Something now stands on the rest of the path: a new one goes round it.
    block = np.vstack([WALL[0], path[len(path) // 2]]), np.append(WALL[1], 0.3)
    f.step(0.05, (0.0, 0.0), (5.0, 0.0), *block, trigger=False)
    assert f.path is not None and not np.array_equal(f.path, path)
    # The robot 1 m off its path: planned anew from where it is.
    f.step(0.1, (0.0, 1.0), (5.0, 0.0), *WALL, trigger=False)
    assert f.path is not None and f.path[0] == pytest.approx((0.0, 1.0))
    # The hold runs out: no more route until the next trigger.
    assert f.step(3.01, (0.0, 1.0), (5.0, 0.0), *WALL, trigger=False) is None
    assert f.path is None


def test_a_route_turns_a_robot_beside_it_back_onto_it():
    path = np.column_stack([np.arange(0.0, 3.01, 0.1), np.zeros(31)])
    assert route_direction(path, 1.0) == pytest.approx(0.0)
    assert route_direction(path, 1.0, np.array([0.0, 0.3])) < -0.2  # back down to the path


def test_a_robot_in_the_path_of_an_obstacle_coming_at_it_is_routed_out_of_it():
    """An obstacle (r 0.4 m) 3 m ahead coming at the robot at 3 m/s: the path it sweeps holds
    the robot, whose route leaves it sideways instead of starting sealed in."""
    objs = [(3.0, 0.0, 0.4, -3.0, 0.0, 0, 2, 1.0)]  # from (3, 0) through the robot at (0, 0)
    here = (0.0, 0.0)
    centres, radii = route_obstacles(np.zeros((0, 2)), np.zeros(0), objs, R_SELF, 0.1, 2.0, here)
    assert (np.hypot(centres[:, 0], centres[:, 1]) > radii).all()  # none holds the robot
    assert centres[:, 0].max() == 3.0  # where the obstacle is now stays blocked
    path = grid_route(here, (-3.0, 0.0), centres, radii, half_width=6.0)
    assert path is not None and _clear_of(path, centres, radii) > 0
    assert np.abs(path[:, 1]).max() >= 0.95  # out of the obstacle's way (r + r_self + 0.05)
