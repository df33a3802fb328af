"""One agent's safety layer: navigation and the CBF filter between eq. 9 and the reference chain.

Per protocol tick, :meth:`SafeMotion.plan` takes the paper's command V_nom (eq. 9,
unchanged) and hands on

    V_nom -> Navigator.step (agents/navigation.py: a way round when the route to the slot
             is blocked or the fields hold the robot back; no deadlock)
          -> Standoff.step (agents/standoff.py: of two robots stopped face to face, each
             pushing into the other, one gives way)
          -> SafetyFilter.filter (agents/safety.py: the closest command that keeps every
             barrier; no collision)

from what this robot senses and hears only (distributed: nothing global):

* obstacles, walls (their closest points) and robots without a brain from the sensor
  reading; a moving obstacle's velocity is estimated from two scans of it (a range sensor
  that tracks what it sees; the first scan assumes it stands still);
* the robots it knows of from shares (its own and relayed, extrapolated by their age, as
  the protocol's team view), within ``safety_range`` m, with their shared velocity: a
  robot heard of takes half of the pair's barrier, one only seen the whole of it;
* the neighbours' detour sides (NeighbourShare.detour), so the team passes an obstacle
  on one side.

Per control tick the agent clips its speed reference along its heading into the
barriers (:meth:`clip_speed`: a two-wheeled robot moves along its heading, not along V),
along the heading it has and the ones it turns through (it brakes while it turns when its
present speed would not be safe once turned), and, told to slow down or reverse at speed,
brakes before it turns when braking straight on is safe (:meth:`hold_heading`). A turn at
speed near barriers goes the way (short, long, or after braking) whose rollout of the
reference chain stays farthest from what it senses (:meth:`choose_turn`, per protocol
tick). Plain floats, and nothing at all while nothing is in reach (no rows), so the
paper's scenario between obstacles pays nothing: the filter solves its QP (DAQP) only when
V_nom breaks a barrier, and the navigator's gap search runs only while a detour is possible.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

from agents.navigation import NavigationParams, NavigationResult, Navigator
from agents.relay import Heard, within
from agents.safety import (
    FALLEN_ROBOT,
    OBSTACLE,
    ROBOT,
    Obj,
    SafetyFilter,
    SafetyParams,
    SafetyResult,
    speed_interval,
)
from agents.standoff import Standoff, StandoffParams
from model.geometry import WALL

SAFETY_MODES = ("cbf", "none")
BRAKE_SPEED = 0.2  # m/s: above this a robot told to slow down brakes before it turns
NAVIGATION_MODES = ("gap", "none")
TURN_PLANS = ("rollout", "none")  # [protocol] turn_plan: see SafeMotion.choose_turn
TURN_MIN = 0.5  # rad: smaller turns are left to the filter and the speed clip
LONG_WAY_MIN = 0.5 * math.pi  # rad: the long way round is a candidate for turns beyond this
TURN_HORIZON, TURN_DT = 1.2, 0.05  # s: the rollout of choose_turn and its step
YAW_TAU, TURN_LAG = 0.1, 0.25  # s: the yaw loop's lag, the speed reference's reaction
# rad: a turn beyond this at speed reverses the robot's velocity; its rollout takes the
# filter's whole reaction lag (SafetyParams.lag), not TURN_LAG
REVERSAL_MIN = 0.75 * math.pi
INERT_ROBOT = 3  # bus.messages.Detected.INERT_ROBOT: upright, no brain, standing still
TRACK_S = 0.5  # s: two scans of an obstacle this close in time give its velocity
DEFAULT_SAFETY, DEFAULT_NAVIGATION = SafetyParams(), NavigationParams()


class SafeMotion:
    """Navigator + safety filter of robot ``robot`` (radius ``r_self``); ``safety`` and
    ``navigation`` select them ("cbf" / "gap", or "none")."""

    def __init__(
        self,
        robot: int,
        r_self: float,
        safety: str = "cbf",
        navigation: str = "gap",
        safety_params: SafetyParams = DEFAULT_SAFETY,
        navigation_params: NavigationParams = DEFAULT_NAVIGATION,
        safety_range: float = 6.0,
        turn_plan: str = "rollout",
        heading_tau: float = 0.3,
        standoff: StandoffParams | None = None,
    ):
        if safety not in SAFETY_MODES:
            raise ValueError(f"safety must be one of {', '.join(SAFETY_MODES)}, got {safety!r}")
        if navigation not in NAVIGATION_MODES:
            raise ValueError(
                f"navigation must be one of {', '.join(NAVIGATION_MODES)}, got {navigation!r}"
            )
        if turn_plan not in TURN_PLANS:
            raise ValueError(f"turn_plan must be one of {', '.join(TURN_PLANS)}, got {turn_plan!r}")
        self.robot = robot
        self.turn_plan = turn_plan
        self.heading_tau = heading_tau  # the reference chain's heading filter (choose_turn)
        self.r_self = float(r_self)
        self.safety, self.navigation = safety, navigation
        self.safety_params, self.navigation_params = safety_params, navigation_params
        self.safety_range = float(safety_range)
        self.v_max = safety_params.v_max
        self.standoff_params = standoff  # None: no give-way rule (agents/standoff.py)
        self.reset()

    def reset(self) -> None:
        self.filter = (
            SafetyFilter(self.r_self, self.safety_params) if self.safety == "cbf" else None
        )
        self.navigator = (
            Navigator(self.robot, self.r_self, self.navigation_params)
            if self.navigation == "gap"
            else None
        )
        self.rows: list[tuple[float, float, float]] = []  # barrier rows for the control ticks
        self.n_hard = 0  # the first n_hard rows are hard (SafetyResult.binding_rows)
        self.objs: list[Obj] = []  # what the last plan saw (choose_turn rolls out against it)
        self.result: SafetyResult | None = None
        self.boxed = False  # pressed between robots at the last plan (NeighbourShare.boxed)
        self.nav_result: NavigationResult | None = None
        sp = self.standoff_params
        self.standoff = Standoff(self.robot, self.r_self, sp) if sp is not None else None
        self._tracks: dict[int, tuple[float, float, float, float, float]] = {}  # t, x, y, vx, vy

    @property
    def on(self) -> bool:
        return self.filter is not None or self.navigator is not None

    @property
    def giving_way(self) -> bool:
        """The last plan gave way to a robot met face to face (agents/standoff.py)."""
        return self.standoff is not None and self.standoff.acting

    @property
    def stalls(self) -> list:
        return self.navigator.stalls if self.navigator is not None else []

    def share(self) -> tuple[int, int, int]:
        """(kind, id, side) of the current detour for NeighbourShare.detour."""
        return self.navigator.share() if self.navigator is not None else (-1, -1, 0)

    # -- per protocol tick ---------------------------------------------------------------------
    def plan(
        self,
        t: float,
        position: tuple[float, float],
        velocity: tuple[float, float],
        V_nom: tuple[float, float],
        slot: tuple[float, float],
        slot_velocity: tuple[float, float],
        detections,
        walls,
        robots: list[Heard],
        neighbour_detours: list[tuple[int, int, int]],
        fresh: bool,
        heading: float | None = None,
        follow: bool = False,
    ) -> tuple[float, float]:
        """The command to follow this protocol tick.

        ``detections`` are the reading's rows (kind, id, x, y, r), ``walls`` its visible wall
        parts, ``robots`` the robots heard of (agents/relay.py Heard: (id, x, y, vx, vy, boxed),
        extrapolated to ``t``; boxed: NeighbourShare.boxed),
        ``fresh`` whether the detections are this tick's scan (else the last one's),
        ``heading`` the robot's (it moves along it), ``follow`` whether V_nom follows the
        predecessor's trail (agents/passage.py: the navigator does not detour then).
        """
        objs = self.objects(t, position, detections, robots, fresh)
        V = V_nom
        if self.navigator is not None and follow:
            self.nav_result = self.navigator.follow(t, position, velocity, V, slot, objs, walls)
            V = self.nav_result.V
        elif self.navigator is not None:
            self.nav_result = self.navigator.step(t, position, velocity, V, slot, slot_velocity,
                                                  objs, walls, neighbour_detours)  # fmt: skip
            V = self.nav_result.V
        if self.standoff is not None:
            V = self.standoff.step(t, position, velocity, V, slot, objs)
            if self.standoff.acting and self.nav_result is not None:
                self.nav_result = replace(self.nav_result, V=V, mode="give_way")
        if self.filter is not None:
            self.result = self.filter.filter(position, velocity, V, objs, heading)
            V = self.result.V
            self.rows, self.n_hard = self.result.binding_rows(self.v_max)
            self.boxed = squeezed(self.result, objs, position, self.r_self, self.safety_params)
        self.objs = objs
        return V

    def objects(
        self,
        t: float,
        position: tuple[float, float],
        detections,
        robots: list[Heard],
        fresh: bool,
    ) -> list[Obj]:
        """What the filter and the navigator see, as :data:`agents.safety.Obj` rows."""
        out: list[Obj] = []
        # A robot boxed in (its share said so) may not move away as its velocity says: with
        # boxed = "obstacle" it is taken as one, standing, and the whole barrier is this
        # robot's (a robot pressed between two others was pushed into the one in front by
        # the one behind, which counted on it fleeing: traced, docs/safety.md round 8).
        still = self.safety_params.boxed == "obstacle"
        share = self.safety_params.robot_share
        # The robots heard of by id, to look the sensed ones up: their index (a dict of the
        # typed rows would hold new tuples of them, unboxed and boxed again).
        heard = {robots[n][0]: n for n in range(len(robots))} if detections else {}
        seen = set()
        for kind, oid, x, y, r in detections or ():
            k, i = int(kind), int(oid)
            if k == OBSTACLE:
                vx, vy = self._track(t, i, x, y) if fresh else self._tracks.get(i, (0,) * 5)[3:]
                out.append((x, y, r, vx, vy, OBSTACLE, i, 1.0))
            elif k == WALL:
                out.append((x, y, r, 0.0, 0.0, WALL, i, 1.0))
            elif k == ROBOT:
                seen.add(i)
                n = heard.get(i, -1)
                if n < 0:
                    out.append((x, y, r, 0.0, 0.0, ROBOT, i, 1.0))
                    continue
                _, _, _, vx, vy, boxed = robots[n]
                if boxed and still:  # where it is, as sensed; how it moves, as it said
                    out.append((x, y, r, 0.0, 0.0, ROBOT, i, 1.0))
                else:
                    out.append((x, y, r, vx, vy, ROBOT, i, share))
            elif k in (FALLEN_ROBOT, INERT_ROBOT):
                seen.add(i)
                out.append((x, y, r, 0.0, 0.0, FALLEN_ROBOT, i, 1.0))
        px, py = position
        reach, r_self = self.safety_range, self.r_self
        for j, x, y, vx, vy, boxed in robots:  # (ids are unique: the order the dict had)
            if j not in seen and within(x - px, y - py, reach):
                if boxed and still:
                    out.append((x, y, r_self, 0.0, 0.0, ROBOT, j, 1.0))
                else:
                    out.append((x, y, r_self, vx, vy, ROBOT, j, share))
        return out

    def _track(self, t: float, oid: int, x: float, y: float) -> tuple[float, float]:
        """An obstacle's velocity from this scan and the last one that saw it."""
        last = self._tracks.get(oid)
        vx = vy = 0.0
        if last is not None and 0 < t - last[0] <= TRACK_S:
            vx, vy = (x - last[1]) / (t - last[0]), (y - last[2]) / (t - last[0])
        self._tracks[oid] = (t, x, y, vx, vy)
        return vx, vy

    # -- per control tick ------------------------------------------------------------------------
    def clip_speed(self, v: float, psi: float, psi_to: float) -> float:
        """``v`` along the heading ``psi`` clipped into the barriers' speed interval along
        ``psi``, the heading ``psi_to`` it turns to, and half-way: a two-wheeled robot moves
        along its heading, so a speed that is safe now but not once it has turned (backing up
        while it turns round; rolling fast while the command swings away) is braked while it
        turns, not after. If those headings leave no common speed, the present one rules."""
        rows = self.rows
        if not rows:
            return v
        lo, hi = _interval(rows, math.cos(psi), math.sin(psi))
        return clip_along(rows, v, psi, psi_to, lo, hi, self.n_hard)

    def choose_turn(
        self,
        position: tuple[float, float],
        heading: float,
        p_dot: float,
        V: tuple[float, float],
        psi_ref: float,
        psi_to: float,
    ) -> str:
        """How a robot that must turn from ``psi_ref`` to ``psi_to`` at speed ``p_dot`` near
        barriers does it: "asked" (the short way), "other" (the long way round, for turns
        beyond LONG_WAY_MIN) or "brake" (straight on to BRAKE_SPEED first, then the short
        way), by a rollout of each over
        TURN_HORIZON s (the heading filter, the yaw loop's lag, the chain's reaction lag and
        accel_max; V held) against the sensed objects: the one whose closest approach is the
        largest, "asked" whenever its own stays above the filter's margin. A two-wheeled
        robot moves along its heading: which way it turns, and whether it brakes first,
        decides what its present speed sweeps across (docs/safety.md, "Turn plan")."""
        if (self.turn_plan == "none" or not self.rows or not self.objs
                or abs(psi_to - psi_ref) < TURN_MIN):  # fmt: skip
            return "asked"
        other = psi_to - math.copysign(2 * math.pi, psi_to - psi_ref)
        lag = (self.safety_params.lag if abs(psi_to - psi_ref) > REVERSAL_MIN
               and abs(p_dot) > BRAKE_SPEED else TURN_LAG)  # fmt: skip
        asked = self._rollout(position, heading, p_dot, V, psi_ref, psi_to, False, lag)
        margin = self.safety_params.margin
        if asked >= margin:
            return "asked"
        ways = [("brake", psi_to, True)]
        if abs(psi_to - psi_ref) > LONG_WAY_MIN:  # else the long way is a pirouette
            ways.append(("other", other, False))
        best, choice = asked, "asked"
        for name, target, brake in ways:
            c = self._rollout(position, heading, p_dot, V, psi_ref, target, brake, lag)
            if c > best + 1e-3:
                best, choice = c, name
        return choice

    def _rollout(self, position, heading, p_dot, V, psi_ref, target, brake,
                 lag: float = TURN_LAG) -> float:  # fmt: skip
        """The smallest surface clearance to the sensed objects over TURN_HORIZON s of the
        unicycle model of the reference chain (see :meth:`choose_turn`)."""
        dt = TURN_DT
        ref_decay, yaw_gain = math.exp(-dt / self.heading_tau), 1.0 - math.exp(-dt / YAW_TAU)
        a_max = self.safety_params.decel * dt
        Vx, Vy = V
        v_cap = math.hypot(Vx, Vy)
        x, y = position
        psi, ref, v = heading, psi_ref, p_dot
        r_self = self.r_self
        # Only what it can reach: its speed stays within max(|p_dot|, |V|); 0.5 m more than
        # that is farther than any clearance the choice compares (the margin, 0.1 m).
        reach = max(abs(p_dot), v_cap) * TURN_HORIZON + 0.5
        objs = [o for o in self.objs
                if math.hypot(x - o[0], y - o[1]) - r_self - o[2]
                < reach + math.hypot(o[3], o[4]) * TURN_HORIZON]  # fmt: skip
        worst = math.inf
        for k in range(round(TURN_HORIZON / dt)):
            t = (k + 1) * dt
            held = brake and abs(v) > BRAKE_SPEED
            if not held:
                ref = target + (ref - target) * ref_decay
            psi += (ref - psi) * yaw_gain
            c, s = math.cos(psi), math.sin(psi)
            cmd = 0.0 if held else min(max(Vx * c + Vy * s, -v_cap), v_cap)
            if t > lag:
                v += min(max(cmd - v, -a_max), a_max)
            x += v * c * dt
            y += v * s * dt
            for cx, cy, rk, vx, vy, _, _, _ in objs:
                d = math.hypot(x - cx - vx * t, y - cy - vy * t) - r_self - rk
                if d < worst:
                    worst = d
        return worst

    def hold_heading(self, p_dot: float, v_along: float, c: float, s: float) -> bool:
        """Brake before turning: a robot rolling faster than BRAKE_SPEED that is told to slow
        to less than half its speed (or to reverse) keeps its heading until it has braked,
        if braking straight on is safe (its speed is inside the barriers' interval along
        it): turning round at speed swings the velocity through everything beside the path.
        If straight on is what is unsafe (a robot ahead), it turns: the approach becomes an
        arc away. A robot backing as its barriers ask keeps its heading too
        (:func:`keeps_heading`, round 16)."""
        if not self.rows:
            return False
        lo, hi = _interval(self.rows, c, s)
        return keeps_heading(p_dot, v_along, lo, hi)


def keeps_heading(p_dot: float, v_along: float, lo: float, hi: float) -> bool:
    """Whether a robot at speed ``p_dot`` along its heading, told ``v_along``, keeps its
    heading instead of turning towards V, given the barriers' interval [lo, hi] of safe
    speeds along it: only while its speed is in it, and either

    * it is pushed back: only speeds backwards along it are safe (what it retreats from is
      in front: a robot closing, or its own stopping distance), and the push decides its
      motion: turning would swing that retreat into what pushes it (traced:
      r16_07_offset_n3, a robot backing from another at 0.2 m/s turned 107 deg in 0.35 s;
      docs/safety.md round 16). Pushed on from behind, it may turn: holding that too left
      teams of eight metres from their slots after a field (measured, round 16); or
    * it brakes first: it rolls faster than BRAKE_SPEED and is told to slow to less than
      half its speed, or to reverse (:meth:`SafeMotion.hold_heading`)."""
    if not lo <= p_dot <= hi:
        return False
    if hi < 0.0:
        return True
    return abs(p_dot) > BRAKE_SPEED and v_along * p_dot < 0.5 * p_dot * p_dot


def squeezed(
    result: SafetyResult, objs: list[Obj], position: tuple[float, float], r_self: float,
    params: SafetyParams,
) -> bool:  # fmt: skip
    """Boxed in (NeighbourShare.boxed): the filter had to relax the robot barriers
    ("robot_slack"), a robot whose barrier it violates pushes it, and on the opposite side
    another such robot, or a hard barrier it holds to (an obstacle, a wall, a robot taken
    whole), stops it; one of the two is within twice the robot margin (surface to surface).
    Pressed against the one, it cannot get out of the way of the other, so it cannot take
    its half of that barrier. (Barriers violated by stopping distances alone, robots metres
    apart on every side, are an approach, not a jam.)"""
    if result.mode != "robot_slack":
        return False
    Vx, Vy = result.V
    px, py = position
    near = 2.0 * params.robot_margin + r_self
    pushed: list[tuple[float, float, bool]] = []  # shared robot rows the command violates
    held: list[tuple[float, float, bool]] = []  # hard rows the command holds to (tight)
    for (ax, ay), bk, o, sh in zip(result.A, result.b, objs, result.row_shared()):
        push = ax * Vx + ay * Vy - bk
        if sh and push > 1e-6:
            side = pushed
        elif not sh and push > -1e-6:
            side = held
        else:
            continue
        side.append((ax, ay, math.hypot(px - o[0], py - o[1]) - o[2] < near))
    return any((a[2] or b[2]) and a[0] * b[0] + a[1] * b[1] < 0.0
               for a, b in itertools.chain(itertools.combinations(pushed, 2),
                                           itertools.product(pushed, held)))  # fmt: skip


def _interval(rows: list[tuple[float, float, float]], c: float, s: float) -> tuple[float, float]:
    """The speeds along (c, s) that meet every row a . V <= b; (inf, -inf) if none."""
    lo, hi = -math.inf, math.inf
    for ax, ay, b in rows:
        a = ax * c + ay * s
        if a > 1e-12:
            q = b / a
            if q < hi:
                hi = q
        elif a < -1e-12:
            q = b / a
            if q > lo:
                lo = q
        elif b < 0:
            return math.inf, -math.inf
    return lo, hi


def clip_along(
    rows: list[tuple[float, float, float]], v: float, psi: float, psi_to: float, lo: float,
    hi: float, n_hard: int,
) -> float:  # fmt: skip
    """:meth:`SafeMotion.clip_speed` given ``(lo, hi) = _interval(rows, cos psi, sin psi)``
    (the agent's control tick has that interval already: :meth:`SafeMotion.hold_heading`'s,
    from the cos and sin of the heading it computed). ``rows`` is not empty; its first
    ``n_hard`` are the hard ones."""
    if lo > hi:  # no safe speed along this heading: the least violating one, hard rows first
        lo, hi = speed_interval([r[:2] for r in rows], [r[2] for r in rows], psi, n_hard)
        return min(max(v, lo), hi)
    if abs(psi_to - psi) > 1e-3:
        # half-way, then psi_to; max/min written out (the same choice on ties and NaN)
        h = 0.5 * (psi + psi_to)
        lo2, hi2 = _interval(rows, math.cos(h), math.sin(h))
        lo2 = lo2 if lo2 > lo else lo
        hi2 = hi2 if hi2 < hi else hi
        if lo2 <= hi2:
            lo, hi = lo2, hi2
        lo2, hi2 = _interval(rows, math.cos(psi_to), math.sin(psi_to))
        lo2 = lo2 if lo2 > lo else lo
        hi2 = hi2 if hi2 < hi else hi
        if lo2 <= hi2:
            lo, hi = lo2, hi2
    return hi if v > hi else lo if v < lo else v


def make(robot: int, r_self: float, protocol, period: float) -> SafeMotion:
    """The safety layer of an agent from its ProtocolParams (agents/agent.py)."""
    sp = replace(protocol.safety_params, v_max=protocol.v_max, period=period)
    nav = replace(protocol.navigation_params, v_max=protocol.v_max)
    return SafeMotion(robot, r_self, protocol.safety, protocol.navigation, sp, nav,
                      protocol.safety_range, protocol.turn_plan, protocol.heading_tau,
                      protocol.standoff_params if protocol.standoff == "give_way" else None)  # fmt: skip
