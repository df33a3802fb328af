"""The two decoupled channels of eq. 2 run as one motion controller: what the L1 (eq. 10-11)
and the LQR + disturbance observer share. Each channel proposes its wheel-torque combination,
the torque limit applies to the pair, and each channel then learns the command it got."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Generic, TypeVar

from model.robot import limit_v


class Channel:
    """One channel's controller. A base class, not a Protocol: the compiled build calls a
    base class's methods through its vtable, a Protocol's by Python's method call (four of
    them per robot per control tick: 2 % of a compiled run's instructions, by callgrind)."""

    __slots__ = ()

    def reset(self, x: Sequence[float]) -> None:
        raise NotImplementedError

    def command(self, X: Sequence[float], R: Sequence[float]) -> float:
        raise NotImplementedError

    def commit(self, v: float) -> None:
        raise NotImplementedError

    def recommit(self, v: float) -> None:
        raise NotImplementedError


LongChannel = TypeVar("LongChannel", bound=Channel)
YawChannel = TypeVar("YawChannel", bound=Channel)


class ChannelPair(Generic[LongChannel, YawChannel]):
    """A controller made of ``_long`` (p, theta: X[0:4]) and ``_yaw`` (psi: X[4:6]); the type
    parameters are the two channels' classes (an attribute's type is not narrowed in a
    subclass: mypyc refuses that)."""

    _long: LongChannel
    _yaw: YawChannel
    wheel_torque_max: float

    def reset(self, X: Sequence[float]) -> None:
        self._long.reset(X[0:4])
        self._yaw.reset(X[4:6])

    def step(self, X: Sequence[float], X_ref: Sequence[float]) -> tuple[float, float]:
        """v = (C_L + C_R, C_L - C_R) for measured X and reference X_ref, within the limits."""
        lo, ya = self._long, self._yaw
        v0, v1 = limit_v(lo.command(X, X_ref), ya.command(X, X_ref), self.wheel_torque_max)
        lo.commit(v0)
        ya.commit(v1)
        return v0, v1
