"""What a robot runs on when its newest reading is late: the reading predicted forward with
the nominal model (eq. 2, discretised: model/discrete.py) and the commands the robot sent.

A reading lost or delayed on the sensor channel leaves the agent (agents/agent.py
``RobotAgent.step``) with the newest reading that reached it. :class:`StatePredictor` starts
from that reading and steps the model one control period at a time, each with the command
sent at the tick it steps from, up to the tick the agent is at; a newer reading replaces the
prediction. (It once compared the reading with the tick predicted to, so a reading always one
tick late, a constant sensor delay of one period, was never taken in and every robot fell
within a second: found by a tester.)

A balancing robot is open-loop unstable: balanced on a prediction, with the paper's
uncertainties, it fell after 0.4 s without readings (a sensor outage of the paper's robot 0;
0.3 s it survived). So once the newest reading is more than ``blind_after`` ticks old
(``[controller] blind_hold_s``, 0.2 s) the predictor gives no state: the agent sends hold
commands, the robot's firmware (plant/firmware.py) balances it on its own sensors where it
is, and the brain starts again from the first recent reading, as at the start.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from bus.messages import SensorReading
from model.discrete import zoh
from model.robot import P_DOT, PSI

SENT_KEPT = 64  # commands kept for predicting over a late reading: 0.32 s at 200 Hz


class StatePredictor:
    """One robot's state at the tick it is at, from its newest reading."""

    def __init__(
        self, A: np.ndarray, B: np.ndarray, Ts: float, blind_after: int | None = None
    ) -> None:
        Phi, Gamma = zoh(A, B, Ts)
        self.blind_after = blind_after  # ticks: a newest reading older than this is not run on
        self._Phi = [[float(v) for v in row] for row in Phi]
        self._Gamma = [[float(v) for v in row] for row in Gamma]
        self.Ts = Ts
        self.reset()

    def reset(self) -> None:
        self.state: list[float] | None = None  # the state it runs on, 8 floats
        self.tick = -1  # the tick it has been predicted to
        self.start = -1  # the tick of the reading it was predicted from
        self.sent: dict[int, tuple[float, float]] = {}  # recent commands, by tick
        self.predicted_ticks = 0  # ticks run on a predicted state (no fresh reading)
        self.blind_ticks = 0  # ticks with a reading older than blind_after (none returned)

    def fresh(self, tick: int, state: list[float]) -> None:
        """A reading of this very tick: the state as read."""
        self.state, self.tick, self.start = state, tick, tick

    def command(self, tick: int, v: tuple[float, float]) -> None:
        """The command sent at ``tick`` (applied over the period that starts there)."""
        self.sent[tick] = v
        self.sent.pop(tick - SENT_KEPT, None)

    def at(
        self, tick: int, reading: SensorReading | None, last: Sequence[float]
    ) -> list[float] | None:
        """The state at ``tick``: the reading, or a prediction from it (``last``: the last
        command, for a tick whose own is not kept); None when there is no reading, or the
        newest is more than ``blind_after`` ticks old (see the module docstring)."""
        if reading is None:
            return None
        if reading.tick == tick:
            self.fresh(tick, list(reading.state))
            return self.state
        blind_after = self.blind_after
        if blind_after is not None and tick - reading.tick > blind_after and not reading.fallen:
            self.blind_ticks += 1
            return None
        if reading.fallen:
            # Lying where it fell: the balancing model (eq. 2) says nothing of it, and
            # predicting with it diverges (to inf within seconds of a fall).
            self.state, self.tick, self.start = list(reading.state), tick, reading.tick
            return self.state
        if self.state is None or self.start < reading.tick:  # a newer reading replaces it
            self.state = list(reading.state)
            self.tick = self.start = reading.tick
        while self.tick < tick:
            self._predict_one(last)
        self.predicted_ticks += 1
        if not all(map(math.isfinite, self.state)):  # never run on an overflowed guess
            self.state, self.tick, self.start = list(reading.state), tick, reading.tick
        return self.state

    def _predict_one(self, last: Sequence[float]) -> None:
        """One control period ahead with the nominal model (eq. 2) and the command sent at
        the tick predicted from (``last`` if it is not kept)."""
        s = self.state
        assert s is not None  # at() set it before predicting
        X = s[2:]
        v0, v1 = self.sent.get(self.tick, last)
        Phi, Gamma = self._Phi, self._Gamma
        new = [sum(Phi[r][c] * X[c] for c in range(6)) + Gamma[r][0] * v0 + Gamma[r][1] * v1
               for r in range(6)]  # fmt: skip
        Ts = self.Ts
        speed = 0.5 * (X[P_DOT] + new[P_DOT])
        heading = 0.5 * (X[PSI] + new[PSI])
        s[0] += Ts * speed * math.cos(heading)
        s[1] += Ts * speed * math.sin(heading)
        s[2:] = new
        self.tick += 1
