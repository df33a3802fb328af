"""No deadlock: a way round obstacles when the straight route to the slot is blocked.

The paper's u3 (eq. 7-8) and the safety filter both act along the obstacle's normal,
so a robot whose slot lies straight behind an obstacle is pushed back exactly against
its pull: a local minimum of the potential fields, or a command the filter reduces to
zero. :class:`Navigator` sits between the protocol's nominal command V_nom and the
safety filter (agents/safety.py) and changes V_nom only while the straight route to
the slot is blocked:

* **Blocked?** The obstacles, walls and fallen robots the robot senses are inflated
  by its radius plus ``clearance`` (the filter's margin): the free directions are
  those whose ray, up to ``reach`` m (or to the slot, if nearer), misses every
  inflated object. A gap narrower than the robot's diameter plus twice the margin is
  closed. Each object blocks an interval of directions, computed exactly for discs
  (walls: their visible part as a chain of discs).
* **Which way.** The robot turns from the slot's direction to the first free
  direction on one side, a rotating-ray rule that is boundary following with a fixed
  turning sense (the Bug family's way out of concave traps): once the side is chosen,
  it is kept until the route to the slot has been clear for ``release_s`` s. The side
  is the one with the smaller turn, unless a neighbour already detours round the same
  object: then its side (``side_bias`` rad of preference), so the team passes an
  obstacle on one side and re-forms behind it. What a robot shares: ``(kind, id, side)``
  of its detour (:meth:`Navigator.share`).
* **Robots.** Two robots closing on each other head-on both steer to their right
  (``pass_side``), the traffic rule that breaks the symmetric deadlock of two filters.
* **Stalls.** Independently, :class:`StallDetector` flags a robot that is far from its
  slot, is not getting closer, and has barely moved over ``stall_window_s``: the
  summary counts these (time, robot). A stall also forces a side choice and a detour.

Plain numpy; the grid route of a robot boxed in (agents/route.py) uses scipy's Dijkstra.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.directions import blocked_intervals, first_free, wall_chain
from agents.route import RouteFollower, route_obstacles
from agents.safety import FALLEN_ROBOT, OBSTACLE, ROBOT, Obj, Sensed
from agents.stall import Stall, StallDetector
from model.geometry import WALL, point_segment_distance, segment_distance

TWO_PI = 2 * np.pi
HALF_PI = 0.5 * np.pi


def _off(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi]."""
    return abs((a - b + np.pi) % TWO_PI - np.pi)


# [protocol.gap] route: when a grid route is followed ("stalled" includes "boxed").
ROUTES = ("boxed", "stalled", "none")


@dataclass(frozen=True)
class NavigationParams:
    """Parameters of the detour and the stall detector (``[protocol.navigation]``)."""

    clearance: float = 0.1  # m: inflation beyond the radii (match the filter's margin)
    reach: float = 3.0  # m: how far ahead a direction must be free
    escape_angle: float = 0.2  # rad: aim this far inside a free gap (at most half of it)
    hug_angle: float = 0.35  # rad per tick: the ray turns back towards the obstacle this far
    side_bias: float = 0.6  # rad: preference for the side a neighbour detours on
    side_tie: float = 1e-6  # rad: turns this close count as a tie (the team's convention)
    release_s: float = 1.0  # s: route clear this long before the detour ends
    catch_up: float = 0.75  # m/s: detour and re-forming speed above the slot's speed
    reform_s: float = 20.0  # s after a detour or the switch back during which it catches up
    reform_speed: float = 1.0  # m/s above the slot's speed while catching up
    reform_error: float = 0.5  # m: catching up stops this close to the slot
    v_max: float = 2.0  # m/s
    pass_side: int = -1  # robots closing head-on steer to their right (-1) or left (+1)
    pass_range: float = 2.0  # m of clearance within which the pass rule acts
    pass_gain: float = 0.6  # lateral speed per closing speed at contact
    stall_window_s: float = 4.0  # s
    stall_speed: float = 0.1  # m/s: net speed over the window below which the robot sits
    stall_error: float = 1.0  # m: stalls are counted only this far from the slot
    stall_progress: float = 0.05  # m/s: error decrease over the window that is progress
    memory_s: float = 20.0  # s: static obstacles and walls seen are remembered this long
    predict_s: float = 2.0  # s: a moving obstacle blocks the path it sweeps over this long
    progress_fraction: float = 0.5  # V_nom closing on the slot below this x its speed: held back
    flip_speed: float = 0.5  # m/s: slower than this, a detour is held up: look through the gap
    route: str = "boxed"  # a grid route out of a pocket; "stalled": out of a stall too
    route_hold_s: float = 3.0  # s: a route is followed to its end, or this long at most
    route_window: float = 6.0  # m: half the side of the square grid round the robot
    route_cell: float = 0.1  # m: the grid's cell

    def __post_init__(self):
        for name in ("reach", "release_s", "stall_window_s", "v_max", "route_hold_s",
                     "route_window", "route_cell"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"navigation.{name}: must be > 0, got {getattr(self, name)}")
        if self.route_window / self.route_cell > 150:  # (301 cells)^2 a plan at most
            raise ValueError("navigation.route_window / route_cell: must be <= 150")
        if self.route not in ROUTES:
            raise ValueError(
                f"navigation.route: must be one of {', '.join(ROUTES)}, got {self.route!r}"
            )
        if self.pass_side not in (-1, 1):
            raise ValueError(f"navigation.pass_side: must be -1 or 1, got {self.pass_side}")


@dataclass
class NavigationResult:
    """What the navigator did at one protocol tick."""

    V: tuple[float, float]  # command for the safety filter
    mode: str  # "direct" (V_nom, maybe the pass rule), "detour", "route" (agents/route.py),
    # "reform" (catching up), "trail" (Navigator.follow); "give_way": SafeMotion's standoff rule
    side: int  # +1 counter-clockwise (obstacle on the right), -1 clockwise, 0 none
    blocking: tuple[int, int] | None  # (kind, id) first blocking the route, if any
    stalled: bool


class Navigator:
    """One agent's detour logic and stall detector (stateful, one per robot)."""

    def __init__(self, robot: int, r_self: float, params: NavigationParams = NavigationParams()):
        self.robot = robot
        self.r_self = float(r_self)
        self.params = params
        self.stall = StallDetector(robot, params)
        self.reset()

    def reset(self) -> None:
        self.side = 0
        self.blocking: tuple[int, int] | None = None
        self.clear_since = -np.inf
        self.stall = StallDetector(self.robot, self.params)
        self._aim: float | None = None  # last detour direction (rad)
        self._turned = 0.0  # how far (rad, >= 0, unwrapped) _aim is turned from the slot's side
        self._following = False  # no short look gets through: follow the boundary (a trap)
        self._start_turn = 0.0
        self._detour_end = -np.inf
        pp = self.params
        self._router = RouteFollower(self.r_self, pp.route_hold_s, pp.route_window, pp.route_cell)
        self._discs: dict[tuple, tuple] = {}  # remembered static discs: key -> (x, y, r, t)
        self._walls: dict[int, tuple] = {}  # remembered walls: id -> (origin, u, s0, s1, th, t)

    @property
    def stalls(self) -> list[Stall]:
        return self.stall.stalls

    def reform_from(self, t: float) -> None:
        """The team switched back to its formation at ``t``: catch up for ``reform_s``."""
        self._detour_end = max(self._detour_end, t)

    def share(self) -> tuple[int, int, int]:
        """What to tell neighbours: (kind, id, side) of the current detour, (-1, -1, 0) if none."""
        if self.side == 0 or self.blocking is None:
            return (-1, -1, 0)
        return (self.blocking[0], self.blocking[1], self.side)

    # -- one protocol tick ---------------------------------------------------------------
    def step(
        self,
        t: float,
        p,
        v_self,
        V_nom,
        goal,
        goal_velocity,
        objects: Sensed | list[Obj],
        walls=None,
        neighbour_sides=(),
    ) -> NavigationResult:
        """The command to hand to the safety filter.

        ``goal`` is the robot's slot and ``goal_velocity`` its velocity; ``objects`` what it
        senses (a :class:`Sensed` or a list of :data:`agents.safety.Obj`: obstacles with
        their velocities, fallen robots, robots, walls as closest points); ``walls`` the
        visible wall segments, rows [id, x1, y1, x2, y2, thickness]
        (model.geometry.visible_walls), for the gap search; ``neighbour_sides`` the
        neighbours' :meth:`share`. While the route is clear and nothing holds the robot
        back, this is a few floats per known object (the gap search's numpy only runs
        while it detours or may have to).
        """
        pp = self.params
        px, py = float(p[0]), float(p[1])
        Vn = (float(V_nom[0]), float(V_nom[1]))
        gx, gy = float(goal[0]), float(goal[1])
        gvx, gvy = float(goal_velocity[0]), float(goal_velocity[1])
        tx, ty = gx - px, gy - py
        dist_goal = math.hypot(tx, ty)
        objs, stalled = self._sense(t, px, py, dist_goal, objects, walls)
        goal_speed = math.hypot(gvx, gvy)
        closing = (Vn[0] * tx + Vn[1] * ty) / dist_goal if dist_goal > 1e-9 else 0.0
        slow = closing < pp.progress_fraction * goal_speed + pp.stall_progress or stalled
        if self.side == 0:
            maybe_blocked, near = self._quick_look(px, py, gx, gy, dist_goal, objs)
            if not maybe_blocked and not (near and dist_goal > pp.stall_error and slow):
                return self._direct(t, (px, py), v_self, Vn, (tx, ty), dist_goal, (gvx, gvy),
                                    objs, stalled)  # fmt: skip
        p_arr, goal_arr = np.array([px, py]), np.array([gx, gy])
        theta_goal = math.atan2(ty, tx) if dist_goal > 1e-9 else 0.0
        intervals, goal_blockers = self._blocking(p_arr, goal_arr, (gvx, gvy), objs)
        blocked = dist_goal > 1e-9 and bool(goal_blockers)
        # Held back near obstacles: far from the slot and the nominal command does not
        # close in on it (u3 balancing u2: a local minimum of the fields), or stalled.
        held = len(intervals) > 0 and dist_goal > pp.stall_error and slow
        pressing = blocked or held
        if pressing:
            self.clear_since = math.inf
        elif self.clear_since == math.inf:
            self.clear_since = t

        detouring = self.side != 0
        if pressing and not detouring:
            self.blocking = goal_blockers[0] if goal_blockers else None
            self.side = self._choose_side(intervals, theta_goal, neighbour_sides)
            detouring = self.side != 0
        elif detouring and not pressing and t - self.clear_since >= pp.release_s:
            self._end_detour(t)
            detouring = False

        if not detouring:
            if pressing and pp.route != "none":  # no side has a free direction: boxed in
                routed = self._route(t, (px, py), v_self, (gx, gy), goal_speed, objs, True, stalled)
                if routed is not None:
                    return routed
            return self._direct(t, (px, py), v_self, Vn, (tx, ty), dist_goal, (gvx, gvy), objs,
                                stalled)  # fmt: skip
        start = self._search_start(theta_goal, blocked)
        aim = first_free(intervals, start, self.side, pp.escape_angle)
        speed_self = math.hypot(float(v_self[0]), float(v_self[1]))
        held_up = stalled or speed_self < pp.flip_speed
        if held_up and (
            aim is None or (not self._following and _off(aim[0], theta_goal) > HALF_PI)
        ):
            aim, start = self._short_look(p_arr, goal_arr, (gvx, gvy), objs, start, theta_goal,
                                          aim)  # fmt: skip
        # Boxed in (no direction free even for the short look), or (route = "stalled") a
        # detour that stalled at a crawl: the rays see no way out, a route may.
        stuck = aim is None or (pp.route == "stalled" and stalled and speed_self < pp.flip_speed)
        if pp.route != "none" and (stuck or t < self._router.until):
            routed = self._route(t, (px, py), v_self, (gx, gy), goal_speed, objs, stuck, stalled)
            if routed is not None:
                return routed
        if aim is None:  # boxed in: leave it to the filter
            return NavigationResult(Vn, "detour", self.side, self.blocking, stalled)
        self._turned = self._start_turn + (self.side * (aim[0] - start)) % TWO_PI
        self._aim = aim[0]
        # At the slot's speed and a little more: not at V_nom's, which saturates at v_max when
        # the robot is far behind (its stopping distance would be most of the sensing range).
        speed = min(goal_speed + pp.catch_up, pp.v_max)
        V = (speed * math.cos(aim[0]), speed * math.sin(aim[0]))
        V = self._pass_rule((px, py), v_self, V, objs)
        return NavigationResult(V, "detour", self.side, self.blocking, stalled)

    def follow(self, t: float, p, v_self, V, goal, objects: Sensed | list[Obj], walls=None):
        """A robot that follows its predecessor's trail (agents/passage.py): the trail is its
        route, so no detour; the memory and the stall detector (against ``goal``, its slot)
        are kept up to date, any detour ends, and the pass rule still applies."""
        px, py = float(p[0]), float(p[1])
        dist_goal = math.hypot(goal[0] - px, goal[1] - py)
        objs, stalled = self._sense(t, px, py, dist_goal, objects, walls)
        if self.side != 0:
            self._end_detour(t)
        self.clear_since = t
        V = self._pass_rule((px, py), v_self, (float(V[0]), float(V[1])), objs)
        return NavigationResult(V, "trail", 0, None, stalled)

    def _sense(self, t: float, px: float, py: float, dist_goal: float,
               objects: Sensed | list[Obj], walls) -> tuple[list[Obj], bool]:  # fmt: skip
        """What a protocol tick senses, remembered, and whether the robot is stalled."""
        objs = objects.rows() if isinstance(objects, Sensed) else objects
        wall_rows = None if walls is None else [tuple(map(float, w)) for w in walls]
        stalled = self.stall.update(t, (px, py), dist_goal)
        self._remember(t, objs, wall_rows)
        return objs, stalled

    def _end_detour(self, t: float) -> None:
        self.side, self.blocking, self._aim, self._turned = 0, None, None, 0.0
        self._following = False
        self._detour_end = t
        self._router.stop()  # a route belongs to the detour it got out of

    def _direct(self, t, p, v_self, V_nom, to_goal, dist_goal, goal_velocity, objs, stalled):
        """Not detouring: V_nom, caught up after a detour, with the pass rule."""
        self._router.stop()
        if self.clear_since == math.inf:
            self.clear_since = t
        V, caught = self._catch_up(t, V_nom, to_goal, dist_goal, goal_velocity)
        V = self._pass_rule(p, v_self, V, objs)
        mode = "reform" if caught else "direct"
        return NavigationResult(V, mode, 0, None, stalled)

    # -- pieces ----------------------------------------------------------------------------
    def _route(self, t: float, p, v_self, goal, goal_speed: float, objs: list[Obj],
               trigger: bool, stalled: bool) -> NavigationResult | None:  # fmt: skip
        """Along a grid route out of a stall or a pocket (agents/route.py
        :class:`RouteFollower`; ``trigger``: stalled, or boxed in), at the detour's speed,
        with the pass rule; None when there is no route to follow."""
        pp = self.params
        centres, rho, _ = self._known()
        avoid = route_obstacles(centres, rho, objs, self.r_self, pp.clearance, pp.predict_s, p)
        heading = self._router.step(t, p, goal, *avoid, trigger)
        if heading is None:
            return None
        speed = min(goal_speed + pp.catch_up, pp.v_max)
        V = self._pass_rule(p, v_self, (speed * math.cos(heading), speed * math.sin(heading)), objs)
        return NavigationResult(V, "route", self.side, self.blocking, stalled)

    def _catch_up(
        self, t, V_nom, to_goal, dist_goal, goal_velocity
    ) -> tuple[tuple[float, float], bool]:
        """For ``reform_s`` after a detour or a formation switch (:meth:`reform_from`), close in
        on the slot at ``reform_speed`` m/s at least; and whether it did (a flag, not the
        identity of the pair: compiled by mypyc, a pair is a new object each time).

        The paper's law closes at k_u = 0.25 m/s per term at most, so a robot that a detour
        left metres behind, or the rear of a long line that must spread into a wedge, would
        take half a minute to re-form; this only acts then, not while the formation is held.
        """
        pp = self.params
        if t - self._detour_end >= pp.reform_s or dist_goal <= pp.reform_error:
            return V_nom, False
        ux, uy = to_goal[0] / dist_goal, to_goal[1] / dist_goal
        want = goal_velocity[0] * ux + goal_velocity[1] * uy
        want += pp.reform_speed * min(1.0, dist_goal - pp.reform_error)
        have = V_nom[0] * ux + V_nom[1] * uy
        if have >= want:
            return V_nom, False
        Vx, Vy = V_nom[0] + (want - have) * ux, V_nom[1] + (want - have) * uy
        speed = math.hypot(Vx, Vy)
        if speed > pp.v_max:
            Vx, Vy = Vx * pp.v_max / speed, Vy * pp.v_max / speed
        return (Vx, Vy), True

    def _capsules(self, objs: list[Obj]) -> list[tuple[float, float, float, float, float]]:
        """Everything the gap search would see, as capsules (ax, ay, bx, by, inflated radius):
        remembered discs and walls, and moving obstacles over the path they sweep."""
        pp = self.params
        grow = self.r_self + pp.clearance
        out = [(x, y, x, y, r + grow) for x, y, r, _ in self._discs.values()]
        for ox, oy, ux, uy, s0, s1, th, _ in self._walls.values():
            out.append((ox + s0 * ux, oy + s0 * uy, ox + s1 * ux, oy + s1 * uy, 0.5 * th + grow))
        for cx, cy, r, vx, vy, kind, _, _ in objs:
            if kind in (OBSTACLE, FALLEN_ROBOT) and math.hypot(vx, vy) >= 1e-3:
                out.append((cx, cy, cx + pp.predict_s * vx, cy + pp.predict_s * vy, r + grow))
        return out

    def _quick_look(self, px, py, gx, gy, dist_goal, objs) -> tuple[bool, bool]:
        """(the route to the slot may be blocked, something is within reach), conservatively:
        capsules contain the gap search's chains of discs, so "no" here is "no" there."""
        maybe_blocked = near = False
        reach = self.params.reach
        for ax, ay, bx, by, rho in self._capsules(objs):
            if not near and point_segment_distance(px, py, ax, ay, bx, by) - rho < reach:
                near = True
            if dist_goal > 1e-9 and segment_distance(px, py, gx, gy, ax, ay, bx, by) < rho:
                maybe_blocked = True
                break
        return maybe_blocked, near

    def _search_start(self, theta_goal: float, blocked: bool) -> float:
        """Where the rotating ray starts: the slot's direction if the route is clear, else
        the last aim turned back towards the obstacle by ``hug_angle``, never past the
        slot's direction. Starting from the last aim, not from the slot, makes the ray
        follow the boundary of a concave trap round and out of it instead of swinging
        back into it (the boundary following of the Bug algorithms). How far the aim is
        turned from the slot's direction is kept unwrapped (it can pass half a turn in a
        trap), so "past the slot's direction" is never mistaken for "nearly a full turn"."""
        self._start_turn = 0.0
        if not blocked or self._aim is None:
            return theta_goal
        raw = self.side * (self._aim - theta_goal)  # the aim's turn, as the slot moved
        turned = self._turned + (raw - self._turned + np.pi) % TWO_PI - np.pi
        self._start_turn = max(turned - self.params.hug_angle, 0.0)
        return theta_goal + self.side * self._start_turn

    def _remember(self, t: float, objs: list[Obj], walls: list | None) -> None:
        """Keep what was seen of static obstacles and walls for ``memory_s`` s.

        A range sensor sees a concave trap only piece by piece; remembering the pieces is
        what lets the rotating ray follow the trap's boundary out instead of turning back
        into it when the far wall drops out of range.
        """
        pp = self.params
        for cx, cy, r, vx, vy, kind, oid, _ in objs:
            still = math.hypot(vx, vy) < 1e-3
            if kind in (OBSTACLE, FALLEN_ROBOT) and still:
                self._discs[(int(kind), int(oid))] = (cx, cy, r, t)
            elif kind == WALL and walls is None:  # walls known by closest points: a trail
                key = (WALL, int(oid), int(round(cx / 0.5)), int(round(cy / 0.5)))
                self._discs[key] = (cx, cy, r, t)
        for wid, x1, y1, x2, y2, th in walls or ():
            self._merge_wall(int(wid), x1, y1, x2, y2, th, t)
        stores: tuple[dict[Any, tuple], ...] = (self._discs, self._walls)  # keys differ: any
        for store in stores:
            if store:
                for old in [k for k, v in store.items() if t - v[-1] > pp.memory_s]:
                    del store[old]

    def _merge_wall(self, wid: int, x1, y1, x2, y2, th: float, t: float) -> None:
        """The union of the parts of wall ``wid`` seen so far (one line, an interval on it)."""
        if wid in self._walls:
            ox, oy, ux, uy, s0, s1, _, _ = self._walls[wid]
            sa = (x1 - ox) * ux + (y1 - oy) * uy
            sb = (x2 - ox) * ux + (y2 - oy) * uy
            self._walls[wid] = (ox, oy, ux, uy, min(s0, sa, sb), max(s1, sa, sb), th, t)
            return
        length = math.hypot(x2 - x1, y2 - y1)
        ux, uy = ((x2 - x1) / length, (y2 - y1) / length) if length > 0 else (1.0, 0.0)
        self._walls[wid] = (x1, y1, ux, uy, 0.0, length, th, t)

    def _known(self) -> tuple[np.ndarray, np.ndarray, list]:
        """Remembered discs and wall chains: centres, inflated radii, keys."""
        pp = self.params
        centres = [v[:2] for v in self._discs.values()]
        rho = [v[2] + self.r_self + pp.clearance for v in self._discs.values()]
        keys = [k[:2] for k in self._discs]
        if self._walls:
            segs = np.array(
                [[ox + s0 * ux, oy + s0 * uy, ox + s1 * ux, oy + s1 * uy]
                 for ox, oy, ux, uy, s0, s1, _, _ in self._walls.values()]
            )  # fmt: skip
            th = np.array([v[6] for v in self._walls.values()])
            c, r, owner = wall_chain(segs, 0.5 * th + self.r_self + pp.clearance)
            ids = list(self._walls)
            centres += list(map(tuple, c))
            rho += r.tolist()
            keys += [(WALL, ids[k]) for k in owner]
        if not centres:
            return np.zeros((0, 2)), np.zeros(0), []
        return np.array(centres, float).reshape(-1, 2), np.array(rho, float), keys

    def _short_look(self, p, goal, goal_velocity, objs, start: float, theta_goal: float, aim):
        """Through the gap ahead instead of round the whole field: when a robot is held up
        (slower than ``flip_speed``, or stalled) and no direction within a right angle of
        the slot's is free for ``reach`` m (a dense field, where every long ray through a
        gap meets the next row), look ``reach`` / 2 and then a passable gap's
        width (2 (r + clearance)) ahead, and take the first that opens a way forward. If
        none does, the robot is at a wall or in a trap: it follows the boundary (the long
        look) until the detour ends, so it cannot swing back into a U it is leaving. The
        A robot **boxed in** (every long ray blocked: a pocket between three discs of a
        field) takes any direction free for the short look, the object on its route counted
        within it only (else its whole cone closes the pocket's exits); it never gives up
        the short look for that. The
        committed side is tried first, then the other one from the slot's direction: in a
        field the next gap is as often on the other side of the disc in front. A robot on
        its way round one large obstacle is not held up, so it never flips (it would swing
        back across the obstacle's front); a robot that is moving keeps the long look, which
        takes it round a field rather than creeping through it."""
        short = 2 * (self.r_self + self.params.clearance)
        boxed = aim is None
        for reach in (0.5 * self.params.reach, short):
            if reach >= self.params.reach:
                continue
            intervals, _ = self._blocking(p, goal, goal_velocity, objs, reach, whole=not boxed)
            for side in (self.side, -self.side):
                near = first_free(intervals, theta_goal if side != self.side else start, side,
                                  self.params.escape_angle)  # fmt: skip
                if near is not None and (boxed or _off(near[0], theta_goal) <= HALF_PI):
                    if side != self.side:
                        self.side, self._start_turn, start = side, 0.0, theta_goal
                    return near, start
        if not boxed:
            self._following = True
        return aim, start

    def _blocking(
        self, p, goal, goal_velocity, objs: list[Obj], reach: float | None = None,
        whole: bool = True,
    ):  # fmt: skip
        """Blocked direction intervals, their objects' keys, and the goal ray's blockers
        (indices into the intervals, nearest first), from what is sensed and remembered;
        directions are free when clear for ``reach`` m (default ``params.reach``)."""
        pp = self.params
        reach = pp.reach if reach is None else reach
        objects = Sensed.from_rows(objs)
        moving = ((objects.kinds == OBSTACLE) | (objects.kinds == FALLEN_ROBOT)) & (
            np.hypot(objects.velocities[:, 0], objects.velocities[:, 1]) >= 1e-3
        )
        centres, rho, keys = self._known()
        if moving.any():  # a moving obstacle blocks where it is and where it goes next
            c0 = objects.centres[moving]
            swept = np.column_stack([c0, c0 + pp.predict_s * objects.velocities[moving]])
            c, r, owner = wall_chain(swept, objects.radii[moving] + self.r_self + pp.clearance)
            centres = np.vstack([centres, c])
            rho = np.concatenate([rho, r])
            mk = [(int(k), int(i)) for k, i in zip(objects.kinds[moving], objects.ids[moving])]
            keys += [mk[k] for k in owner]
        if len(rho) == 0:
            return np.zeros((0, 2)), []
        to_goal = goal - p
        dist_goal = float(np.hypot(*to_goal))
        # The goal ray: blocked by a known object met before the slot. An object holding
        # a slot that stands still is where the robot waits, not a blocker.
        blockers, hits = [], np.zeros(len(rho), bool)
        if dist_goal > 1e-9:
            u = to_goal / dist_goal
            rel = centres - p
            along = rel @ u
            perp = np.abs(rel @ np.array([-u[1], u[0]]))
            hit_at = along - np.sqrt(np.maximum(rho * rho - perp * perp, 0.0))
            inside_self = np.hypot(rel[:, 0], rel[:, 1]) <= rho
            hits = (perp < rho) & (along > 0) & (hit_at <= dist_goal)
            hits |= inside_self & (along > 0)
            goal_inside = np.hypot(*(goal[None] - centres).T) < rho
            if math.hypot(*goal_velocity) <= 0.05:
                hits &= ~goal_inside
            order = np.argsort(np.where(hits, hit_at, np.inf))
            blockers = [keys[i] for i in order if hits[i]]
        # The nearest object blocking the route to the slot counts at any distance (all of
        # it: its whole tangent cone), the rest within reach: so the direction search never
        # calls the slot's direction free while the route is known to be blocked (no
        # dithering at reach), and in a field the robot weaves round one object at a time
        # instead of taking the cones of every object behind it as one wall.
        if not whole:  # boxed in (_short_look): everything counts within reach only
            cone = np.zeros(len(rho), bool)
        else:
            cone = np.array([k == blockers[0] for k in keys]) if blockers else hits
        intervals, _ = blocked_intervals(p, centres, rho, np.where(cone, np.inf, reach))
        return intervals, blockers

    def _choose_side(self, intervals, theta_goal, neighbour_sides) -> int:
        """The side with the smaller turn, unless neighbours already detour.

        A neighbour going round the same obstacle, or one joined to it by gaps too narrow
        to pass (one cluster, as far as this robot knows it), decides: the team passes
        it on one side and re-forms behind. Other detouring neighbours only bias the
        choice by ``side_bias`` rad. Turns within ``side_tie`` rad of each other (robots
        meeting a symmetric obstacle at the same tick, before any share arrives) go to the
        side opposite ``pass_side``: a fixed convention, so they agree without talking.
        """
        pp = self.params
        turns = {}
        for side in (1, -1):
            aim = first_free(intervals, theta_goal, side)
            turns[side] = np.inf if aim is None else aim[1]
        if not np.isfinite(turns[1]) and not np.isfinite(turns[-1]):
            return 0
        same, other = 0, 0
        for kind, oid, side in neighbour_sides:
            if side not in (1, -1):
                continue
            if self._same_cluster((int(kind), int(oid))):
                same += side
            else:
                other += side
        if same and np.isfinite(turns[int(np.sign(same))]):
            return int(np.sign(same))
        if other:
            turns[int(np.sign(other))] -= pp.side_bias
        if abs(turns[1] - turns[-1]) < pp.side_tie:
            return -pp.pass_side  # near-symmetric: one convention for the whole team
        return 1 if turns[1] < turns[-1] else -1

    def _same_cluster(self, key: tuple[int, int]) -> bool:
        """Whether ``key`` is the object this robot is blocked by, or touches it once both
        are inflated (no passable gap between them), among the objects it knows."""
        if self.blocking is None:
            return False
        if key == self.blocking:
            return True
        centres, rho, keys = self._known()
        mine = [i for i, k in enumerate(keys) if k == self.blocking]
        theirs = [i for i, k in enumerate(keys) if k == key]
        if not mine or not theirs:
            return False
        cluster = set(mine)
        frontier = list(mine)
        # Grow my obstacle's cluster through overlapping inflated discs (few dozen discs).
        while frontier:
            i = frontier.pop()
            gap = np.hypot(*(centres - centres[i]).T) - rho - rho[i]
            for j in np.flatnonzero(gap < 0):
                if int(j) not in cluster:
                    cluster.add(int(j))
                    frontier.append(int(j))
        return any(j in cluster for j in theirs)

    def _pass_rule(self, p, v_self, V, objs: list[Obj]) -> tuple[float, float]:
        """Steer to ``pass_side`` of robots that are closing head-on."""
        pp = self.params
        speed = math.hypot(V[0], V[1])
        if speed < 1e-6:
            return V
        px, py = p
        vsx, vsy = float(v_self[0]), float(v_self[1])
        Vx, Vy = V
        out = V
        for cx, cy, r, vx, vy, kind, _, _ in objs:
            if kind != ROBOT:
                continue
            dx, dy = cx - px, cy - py
            d = max(math.hypot(dx, dy), 1e-9)
            ex, ey = dx / d, dy / d
            clearance = d - self.r_self - r
            closing = (vsx - vx) * ex + (vsy - vy) * ey
            if clearance < pp.pass_range and closing > 0.1 and (Vx * ex + Vy * ey) / speed > 0.7:
                g = pp.pass_gain * closing * (1 - max(clearance, 0.0) / pp.pass_range)
                # pass_side -1: to the right of the other robot.
                out = (out[0] - pp.pass_side * g * ey, out[1] + pp.pass_side * g * ex)
        return out
