"""The team's pace along the target's path: the virtual navigator waits for a team that lags.

A target that moves on regardless leaves a team slowed by obstacles ever further behind,
and the robots' speed limit caps how fast they catch up (v_max - |v_target|, 0.5-1 m/s for
the paper's robots), so the formation is not back for tens of seconds after a dense field.
With formation feedback to the virtual leader (Egerstedt and Hu, IEEE T-RA 17(6), 2001; Ren
and Beard, J. Guid. Control Dyn. 27(1), 2004) the target's progress slows as the team lags:
every robot tracks c(t - D) instead of eq. 6's c(t), where D, the team's delay on the
path's schedule, grows while a robot lags behind its slot along the path:

    dD_i/dt = 1 - pace(lag_i),   D_i <- max(D_i, D_j of every neighbour heard)

pace(lag) is 1 up to ``lag_slow_m``, 0 from ``lag_stop_m`` on, linear between, and never
more than lets the robot, at its speed limit, close the lag within ``catch_up_s``: the
target's speed v_path pace <= v_max - lag / catch_up_s (a robot behind catches up at
v_max less the target's speed, 0.5 m/s on a 1.5 m/s path). D only
grows, so the target never goes back; the max over neighbours (a max-consensus: every
robot reaches the team's largest D one graph hop per protocol tick, and a late share
carries a D no larger than the sender's now) is the distributed part: each agent works
from its own lag and what it hears, nothing global.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class PaceParams:
    """[target] pace = "team": the along-path lags where the target slows and stops."""

    # The paper's scenario lags at most 3.7 m behind a slot (robot 1 in the line, t = 54 s),
    # so the default leaves it as it was; from 4 m the catch-up at v_max - v_target takes
    # several seconds, and a robot 8 m behind holds the target until it closes in.
    lag_slow_m: float = 4.0
    lag_stop_m: float = 20.0
    # The paper's path (1 m/s, lags up to 3.7 m) never meets this cap (lags above 5 m would);
    # a 1.5 m/s path slows from 2.5 m on. 0: off.
    catch_up_s: float = 5.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.lag_slow_m < self.lag_stop_m < math.inf):
            raise ValueError(
                f"pace lags must satisfy 0 <= slow < stop, got {self.lag_slow_m}, {self.lag_stop_m}"
            )
        if not 0.0 <= self.catch_up_s < math.inf:
            raise ValueError(f"pace catch_up_s must be >= 0 (0: off), got {self.catch_up_s}")


def along_path_lag(
    position: tuple[float, float], slot: tuple[float, float], heading: float
) -> float:
    """How far the robot is behind its slot along the path's heading (0 when level or ahead)."""
    lag = (slot[0] - position[0]) * math.cos(heading) + (slot[1] - position[1]) * math.sin(heading)
    return lag if lag > 0.0 else 0.0


def pace(
    lag: float, params: PaceParams, path_speed: float = 0.0, speed_max: float = math.inf
) -> float:
    """The fraction of the path's speed the target keeps for a robot ``lag`` m behind, on a
    path moving at ``path_speed`` for robots as fast as ``speed_max`` (the cap by
    ``catch_up_s`` needs both; 0 turns it off)."""
    if lag <= params.lag_slow_m:
        share = 1.0
    elif lag >= params.lag_stop_m:
        return 0.0
    else:
        share = (params.lag_stop_m - lag) / (params.lag_stop_m - params.lag_slow_m)
    if path_speed > 0.0 and params.catch_up_s > 0.0:
        cap = (speed_max - lag / params.catch_up_s) / path_speed
        if cap < share:
            share = cap if cap > 0.0 else 0.0
    return share


def path_time(t: float, behind: float) -> float:
    """Where on the path's schedule a team ``behind`` s late is at ``t``: t - D, never
    before the path's start (what the agents track and the history measures against)."""
    tau = t - behind
    return tau if tau > 0.0 else 0.0


def merged_delay(own: float, heard: Iterable[float]) -> float:
    """D_i <- max(D_i, D_j): the largest schedule delay the robot knows of."""
    for d in heard:
        if d > own:
            own = d
    return own


class Schedule:
    """One robot's place on the target path's schedule: its delay D (``behind``) and the
    target's pace over the last protocol period (``rate``, d(t - D)/dt). With ``params``
    None the target keeps the path's time: D stays 0."""

    def __init__(
        self, params: PaceParams | None, period: float, speed_max: float = math.inf
    ) -> None:
        self.params = params
        self.period = period  # s between protocol ticks
        self.speed_max = speed_max  # the robots' planar speed limit (pace's catch-up cap)
        self.behind = 0.0
        self.rate = 1.0
        self._slowed = 0.0  # what its own lag adds to D by the next protocol tick
        # It shares the team's D: from the run's start (every D is 0 then), or once a
        # brain that started later (a restart) has heard a neighbour.
        self._synced = False

    def time(self, t: float) -> float:
        """Where on the path's schedule the team is at ``t``: :func:`path_time`."""
        return path_time(t, self.behind)

    def paced(self, state: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """The path's ``state`` [x, y, vx, vy] at :meth:`time`, moving at the team's pace."""
        x, y, vx, vy = state
        return x, y, vx * self.rate, vy * self.rate

    def merge(self, t: float, heard: Iterable[float]) -> None:
        """At a protocol tick at ``t``, before the target is taken: its own lag since the
        last one, then the largest D of the neighbours heard (none larger than t: a share
        cannot be further behind than the run is long).

        Once synced, D grows by at most a protocol period per period: a larger D heard (two
        parts of a partitioned team meeting again) stops its target until it is caught up,
        and never sends it back along the path. A brain that starts late (a restart) takes
        the team's D at once from the first share it hears."""
        if self.params is None:
            return
        if t <= 0.5 * self.period:
            self._synced = True  # the run's start: every robot's D is 0
        before = self.behind
        heard = list(heard)
        most = merged_delay(before + self._slowed, heard)
        if most > t:
            # D <= t, as every share is checked to be: a share's D beyond it, or its own
            # after rounding over a long stop
            most = t
        if self._synced and most >= before + self.period:
            self.behind, self.rate = before + self.period, 0.0
        else:
            self.behind = most
            rate = 1.0 - (most - before) / self.period
            self.rate = rate if rate > 0.0 else 0.0
        if self.behind > 0.0 and t - self.behind <= 0.0:
            self.rate = 0.0  # held at the path's start: the target stands
        self._synced = self._synced or bool(heard)

    def lagged(self, lag: float, counts: bool = True, path_speed: float = 0.0) -> None:
        """The robot is ``lag`` m behind its slot along the path, whose own speed is
        ``path_speed``: D grows by the pace it leaves the target until the next protocol
        tick. It does not (``counts`` False) for a fallen robot, a target that stands, or a
        robot that does not know of every member of the team (on a distance-limited graph:
        out of reach, its D would hold back only its own target, and leave it behind for
        good)."""
        if self.params is not None:
            share = pace(lag, self.params, path_speed, self.speed_max) if counts else 1.0
            self._slowed = self.period * (1.0 - share)
