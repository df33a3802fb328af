"""The scene's tables: the target's path, obstacles (still or moving), walls, and the
parameters of the safety layer ([protocol.cbf], [protocol.gap]).

Readers as in :mod:`formation.scenario.sections` (one per table, every key checked, one
line naming the file and the key); ``docs/scenario.md`` lists every key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agents.navigation import ROUTES, NavigationParams
from agents.pace import PaceParams
from agents.safety import BOXED_RULES, SafetyParams
from formation.config import Table, all_of, at_most, in_range, non_negative, one_of, positive
from formation.scenario.sections.base import known_keys
from model.trajectory import THEN, GeometryError, Motion

# -- [target], [[obstacles]], [[walls]] ---------------------------------------------------------
ROUTE_KEYS = ("waypoints", "speeds_m_s", "then", "corner_radius_m")  # a path along waypoints
TARGET_KEYS = ("start", "speed_m_s", "heading", "informed", "pace", "pace_lag_m",
               "pace_catch_up_s", *ROUTE_KEYS)  # fmt: skip
PACES = ("team", "fixed")  # [target] pace: the target waits for a lagging team, or keeps time
OBSTACLE_KEYS = ("center", "radius_m", "velocity", *ROUTE_KEYS)
WALL_KEYS = ("start", "end", "thickness_m")


def _points(t: Table, key: str, required: bool = False) -> tuple[tuple[float, float], ...] | None:
    """A list of [x, y] points (finite numbers), or None if absent."""
    value = t.get(key, list, None, required=required)
    if value is None:
        return None
    if not value or not all(isinstance(p, list) and len(p) == 2 for p in value):
        raise t.fail(key, f"must be a non-empty list of [x, y] points, got {value!r}")
    return tuple((float(t.value(key, x, float, None)), float(t.value(key, y, float, None)))
                 for x, y in value)  # fmt: skip


def _speeds(t: Table, legs: int) -> float | tuple[float, ...]:
    """``speeds_m_s``: one speed (m/s, > 0) for every leg, or one per leg."""
    value = t.get("speeds_m_s", (float, list), required=True)
    if isinstance(value, float):
        if not 0 < value <= 100:
            raise t.fail("speeds_m_s", f"must be in (0, 100] m/s, got {value!r}")
        return value
    speeds = t.numbers("speeds_m_s", None, check=all_of(positive, at_most(100.0)), required=True)
    if len(speeds) != legs:
        raise t.fail("speeds_m_s", f"need one speed per leg ({legs}) or one for all, "
                     f"got {len(speeds)}")  # fmt: skip
    return speeds


def _route(t: Table, start: tuple[float, float], thens: tuple[str, ...]) -> Motion | None:
    """``waypoints`` (driven from ``start``), ``speeds_m_s``, ``then``, ``corner_radius_m``,
    as a Motion; None without waypoints (the other keys are then refused)."""
    waypoints = _points(t, "waypoints")
    if waypoints is None:
        for key in ("speeds_m_s", "then", "corner_radius_m"):
            if t.has(key):
                raise t.fail(key, "only with waypoints")
        return None
    speeds = _speeds(t, len(waypoints))
    then = t.get("then", str, "stop", one_of(thens))
    radius = t.number("corner_radius_m", 0.0, non_negative)
    try:
        return Motion.along((start, *waypoints), speeds, then, corner_radius=radius)
    except GeometryError as exc:
        raise t.fail("waypoints", str(exc)) from None


@dataclass(frozen=True)
class TargetSection:
    start: tuple[float, float]
    speed_m_s: float
    heading_rad: float  # with waypoints: the first leg's
    informed: tuple[int, ...] | None  # robots that know the target; None: all
    motion: Motion | None = None  # along waypoints; None: start + velocity t
    pace: PaceParams | None = PaceParams()  # None: "fixed", the path's own schedule


def _no_repeat(t: Table, key: str, ids: list[int]) -> None:
    """A robot id listed twice is refused: the list is a set, so a repeat is a slip (an id
    meant to be another one, which would then not be informed)."""
    seen: set[int] = set()
    for i in ids:
        if i in seen:
            raise t.fail(key, f"robot {i} is listed twice")
        seen.add(i)


def read_target(t: Table, to_rad: float) -> TargetSection:
    """[target]: a straight path (start, speed, heading) or waypoints; who is informed."""
    known_keys(t, TARGET_KEYS)
    # The paper's numerical example: the target leaves the origin at 45 degrees.
    default_heading = 45.0 if to_rad != 1.0 else math.pi / 4
    informed = t.get("informed", list, None)
    if informed is not None:
        if not informed or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                                   for i in informed):  # fmt: skip
            raise t.fail("informed", f"must be a non-empty list of robot ids, got {informed!r}")
        _no_repeat(t, "informed", informed)
        informed = tuple(sorted(informed))
    start = t.pair("start", (0.0, 0.0))
    pace = _pace(t)
    motion = _route(t, start, THEN)
    if motion is not None:
        for key in ("speed_m_s", "heading"):
            if t.has(key):
                raise t.fail(key, "give either speed_m_s and heading, or waypoints")
        _, _, vx, vy, heading, _ = motion.pose(0.0)
        target = TargetSection(start, math.hypot(vx, vy), heading, informed, motion, pace)
    else:
        target = TargetSection(
            start=start,
            speed_m_s=t.number("speed_m_s", 1.0, all_of(non_negative, at_most(100.0))),
            heading_rad=t.number("heading", default_heading) * to_rad,
            informed=informed,
            pace=pace,
        )
    t.done()
    return target


def _pace(t: Table) -> PaceParams | None:
    """[target] pace and pace_lag_m (agents/pace.py): "team" (default) or "fixed"."""
    mode = t.get("pace", str, "team", one_of(PACES))
    d = PaceParams()
    lags = t.pair("pace_lag_m", (d.lag_slow_m, d.lag_stop_m), non_negative)
    catch_up = t.number("pace_catch_up_s", d.catch_up_s, non_negative)
    if mode == "fixed":
        for key in ("pace_lag_m", "pace_catch_up_s"):
            if t.has(key):
                raise t.fail(key, 'has no effect with pace = "fixed" (the target keeps time)')
        return None
    if not lags[0] < lags[1]:
        raise t.fail("pace_lag_m", f"must be [slow, stop] with slow < stop, got {list(lags)}")
    return PaceParams(*lags, catch_up_s=catch_up)


@dataclass(frozen=True)
class Obstacles:
    """Disc obstacles: where they are at t = 0, and how they move (None: still)."""

    discs: tuple[tuple[float, float, float], ...]  # x, y, radius
    motions: tuple[Motion | None, ...]


def read_obstacles(tables: list[Table]) -> Obstacles:
    discs, motions = [], []
    for o in tables:
        known_keys(o, OBSTACLE_KEYS)
        x, y = o.pair("center", required=True)
        discs.append((x, y, o.number("radius_m", required=True, check=positive)))
        velocity = o.pair("velocity")
        motion = _route(o, (x, y), ("stop", "loop", "reverse", "continue"))
        if velocity is not None:
            if motion is not None:
                raise o.fail("velocity", "give either velocity or waypoints")
            motion = Motion.constant((x, y), velocity) if any(velocity) else None
        motions.append(motion)
        o.done()
    return Obstacles(tuple(discs), tuple(motions))


def read_walls(tables: list[Table]) -> tuple[tuple[float, float, float, float, float], ...]:
    """[[walls]]: segments ``start`` - ``end`` with ``thickness_m`` (default 0.2)."""
    out = []
    for w in tables:
        known_keys(w, WALL_KEYS)
        x1, y1 = w.pair("start", required=True)
        x2, y2 = w.pair("end", required=True)
        if (x1, y1) == (x2, y2):  # a dot of diameter thickness_m: a typo, not a wall
            raise w.fail("end", f"the same point as start ({x1:g}, {y1:g}): a wall of zero "
                         "length (a round obstacle is an [[obstacles]] entry)")  # fmt: skip
        out.append((x1, y1, x2, y2, w.number("thickness_m", 0.2, all_of(non_negative,
                                                                          at_most(100.0)))))  # fmt: skip
        w.done()
    return tuple(out)


def read_cbf(t: Table, period: float) -> SafetyParams:
    """[protocol.cbf]: the safety filter (agents/safety.py, docs/safety.md)."""
    d = SafetyParams()
    p = SafetyParams(
        gamma=t.number("gamma", d.gamma, all_of(positive, at_most(1e3))),
        margin=t.number("margin_m", d.margin, in_range(0.0, 10.0)),
        robot_margin=t.number("robot_margin_m", d.robot_margin, in_range(0.0, 10.0)),
        lag=t.number("lag_s", d.lag, in_range(0.0, 10.0)),
        decel=t.number("decel_m_s2", d.decel, all_of(positive, at_most(100.0))),
        escape=t.number("escape_m_s", d.escape, in_range(0.0, 10.0)),
        obstacle_escape=t.number("obstacle_escape_m_s", d.obstacle_escape, in_range(0.0, 10.0)),
        accel_lead=t.number("accel_lead_s", d.accel_lead, in_range(0.0, 10.0)),
        robot_share=t.number(
            "robot_share", d.robot_share, lambda v: None if 0 < v <= 1 else "must be in (0, 1]"
        ),  # fmt: skip
        boxed=t.get("boxed", str, d.boxed, one_of(BOXED_RULES)),
        period=period,
    )
    t.done()
    return p


def read_gap(t: Table) -> NavigationParams:
    """[protocol.gap]: the navigator (agents/navigation.py, docs/safety.md)."""
    d = NavigationParams()
    side = t.get("pass_side", str, "right" if d.pass_side == -1 else "left",
                 one_of(("right", "left")))  # fmt: skip
    route = t.get("route", str, d.route, one_of(ROUTES))
    _route_keys_need_a_route(t, route)
    window = t.number("route_window_m", d.route_window, in_range(1.0, 50.0))
    cell = t.number("route_cell_m", d.route_cell, in_range(0.02, 1.0))
    if window / cell > 150:  # NavigationParams' bound, said with the keys
        raise t.fail("route_cell_m", f"route_window_m / route_cell_m must be <= 150, got "
                     f"{window:g} / {cell:g}")  # fmt: skip
    p = NavigationParams(
        clearance=t.number("clearance_m", d.clearance, in_range(0.0, 10.0)),
        reach=t.number("reach_m", d.reach, all_of(positive, at_most(100.0))),
        release_s=t.number("release_s", d.release_s, all_of(positive, at_most(600.0))),
        catch_up=t.number("catch_up_m_s", d.catch_up, in_range(0.0, 10.0)),
        reform_s=t.number("reform_s", d.reform_s, in_range(0.0, 1e4)),
        reform_speed=t.number("reform_speed_m_s", d.reform_speed, in_range(0.0, 10.0)),
        memory_s=t.number("memory_s", d.memory_s, in_range(0.0, 1e4)),
        predict_s=t.number("predict_s", d.predict_s, in_range(0.0, 60.0)),
        stall_window_s=t.number(
            "stall_window_s", d.stall_window_s, all_of(positive, at_most(600.0))
        ),
        stall_speed=t.number("stall_speed_m_s", d.stall_speed, in_range(0.0, 10.0)),
        stall_error=t.number("stall_error_m", d.stall_error, in_range(0.0, 1e3)),
        flip_speed=t.number("flip_speed_m_s", d.flip_speed, in_range(0.0, 10.0)),
        pass_side=-1 if side == "right" else 1,
        route=route,
        route_hold_s=t.number("route_hold_s", d.route_hold_s, all_of(positive, at_most(600.0))),
        route_window=window,
        route_cell=cell,
    )
    t.done()
    return p


ROUTE_PARAMS = ("route_hold_s", "route_window_m", "route_cell_m")  # the grid route's


def _route_keys_need_a_route(t: Table, route: str) -> None:
    """The grid route's parameters with ``route = "none"`` (no route is ever planned)."""
    given = [k for k in ROUTE_PARAMS if t.has(k)]
    if route == "none" and given:
        raise t.fail(given[0], 'a parameter of the grid route, but route = "none" (no route '
                     "is planned): remove it, or choose a route")  # fmt: skip
