"""Two robots stopped face to face, each pushing into the other: one gives way.

In a gap too narrow for two, two robots that meet can each want the place the other
holds: robot A's way round (its detour) leads through B and B's through A. The safety
filter then stops both (their barrier's normals oppose the commands), and the fields and
the navigator keep them there: a deadlock of the pair that neither the stall detector's
route (it treats the other robot as a wall) nor the pass rule (it needs a closing speed)
undoes (traced: ``r2_23_dense_n8`` of the probe, robots 0 and 1 side by side in a 1.9 m
gap from t = 20 s to the end; docs/safety.md, round 10).

The rule, per protocol tick, from what the robot senses and hears only: when a robot is
within ``range_m`` of this one, both move slower than ``speed`` m/s, and this one's
command points into it (within 60 deg) for ``hold_s`` seconds, this robot gives way if
moving away from the other one brings it closer to its slot, or, if not, when its id is the
higher: for ``give_way_s`` seconds it moves away from the other robot at
``give_way_speed``. Both robots decide alike from the same two positions, so where both
see the standoff at least one of the pair gives way. The other's command need not point
back into this one (its own way round may lead past it, into a disc), so the other may
not see it: a standoff that lasts ``2 hold_s`` (the other still standing) makes this one
give way whatever the ids (round 16). The filter keeps the move safe (it slides along
what it touches).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agents.safety import ROBOT, Obj

STANDOFF_MODES = ("give_way", "none")  # [protocol] standoff
POINTS_AT = 0.5  # cos 60 deg: the command points into the other robot


@dataclass(frozen=True)
class StandoffParams:
    """``[protocol.give_way]`` (docs/safety.md, round 10)."""

    range_m: float = 0.4  # m: clearance between the two robots
    speed: float = 0.1  # m/s: both robots slower than this
    hold_s: float = 1.0  # s: the standoff lasts this long before one gives way
    give_way_s: float = 2.0  # s: how long it moves away
    give_way_speed: float = 0.5  # m/s

    def __post_init__(self):
        for name in ("range_m", "speed", "hold_s", "give_way_s", "give_way_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"standoff.{name}: must be > 0, got {getattr(self, name)}")


class Standoff:
    """One robot's standoff detector and give-way move (stateful, one per robot)."""

    def __init__(self, robot: int, r_self: float, params: StandoffParams = StandoffParams()):
        self.robot = robot
        self.r_self = float(r_self)
        self.params = params
        self.reset()

    def reset(self) -> None:
        self.other = -1  # the robot of the standoff (or the one it gives way to)
        self.since = math.inf  # when the standoff with it began
        self.until = -math.inf  # giving way until then
        self.count = 0  # give-way moves so far
        self.acting = False  # the last step returned the give-way move

    def step(self, t: float, p: tuple[float, float], v_self: tuple[float, float],
             V: tuple[float, float], goal: tuple[float, float],
             objs: list[Obj]) -> tuple[float, float]:  # fmt: skip
        """``V`` (the navigator's command), or the give-way move while one lasts."""
        self.acting = False
        pp = self.params
        px, py = p
        if t < self.until:
            for cx, cy, r, _, _, kind, oid, _ in objs:
                if kind == ROBOT and oid == self.other:
                    d = math.hypot(cx - px, cy - py)
                    if d - self.r_self - r < pp.range_m + 0.5 and d > 1e-9:
                        s = pp.give_way_speed / d
                        self.acting = True
                        return ((px - cx) * s, (py - cy) * s)
            self.until = -math.inf  # out of sight or clear of it: done
            self.other, self.since = -1, math.inf
            return V
        self.until = -math.inf
        speed_V = math.hypot(V[0], V[1])
        pressed = None
        if math.hypot(v_self[0], v_self[1]) < pp.speed and speed_V > pp.speed:
            for cx, cy, r, vx, vy, kind, oid, _ in objs:
                if kind != ROBOT or math.hypot(vx, vy) >= pp.speed:
                    continue
                dx, dy = cx - px, cy - py
                d = math.hypot(dx, dy)
                if (d > 1e-9 and d - self.r_self - r < pp.range_m
                        and (V[0] * dx + V[1] * dy) > POINTS_AT * speed_V * d):  # fmt: skip
                    pressed = (oid, dx / d, dy / d)
                    break
        if pressed is None:
            self.other, self.since = -1, math.inf
            return V
        oid, ex, ey = pressed
        if oid != self.other:
            self.other, self.since = oid, t
            return V
        if t - self.since < pp.hold_s:
            return V
        gx, gy = goal[0] - px, goal[1] - py
        # The other may not see the standoff (its command need not point back into this
        # robot): if it has not moved after another hold_s, this one gives way whatever
        # the ids (traced: r16_08_dense_n8, docs/safety.md round 16).
        if (-(ex * gx + ey * gy) > 0.0 or self.robot > oid
                or t - self.since >= 2.0 * pp.hold_s):  # fmt: skip
            self.until = t + pp.give_way_s
            self.since = self.until  # another standoff after it waits hold_s again
            self.count += 1
            self.acting = True
            return (-ex * pp.give_way_speed, -ey * pp.give_way_speed)
        return V
