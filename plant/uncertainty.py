"""The paper's uncertainties (section 4, eq. 10): w(t), theta(t), delta(t).

The plant applies them to the torque command v = [C_L + C_R, C_L - C_R]::

    v_applied = w * v + theta(t)^T X + delta(t)

This reading of eq. 10 keeps w as actuator effectiveness on the whole command
(the paper's w = [1, 1] makes it moot) and theta, delta as matched
disturbances. ``theta(t)`` is a (6 x 2) matrix whose non-zero entries are
``amplitude * sin(omega * t)``; the paper's ``sin(pi*u/2)`` is read with u the
simulation clock (docs/paper-checks.md). ``delta(t)`` is band-limited white noise as in
Simulink: a Gaussian sample held for ``sample_time`` with variance
``noise_power / sample_time``, from a seeded generator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_BATCH = 64  # noise samples drawn at once


@dataclass(frozen=True)
class ThetaTerm:
    """One entry theta[state, channel] = amplitude * sin(omega * t + phase).

    omega = 0 with phase = pi/2 gives a constant entry."""

    state: int  # index into X = [p, theta, p_dot, theta_dot, psi, psi_dot]
    channel: int  # 0: C_L + C_R, 1: C_L - C_R
    amplitude: float
    omega: float  # rad/s
    phase: float = 0.0  # rad


@dataclass(frozen=True)
class Uncertainty:
    """Everything the plant adds to a robot's commanded torques."""

    w: tuple[float, float] = (1.0, 1.0)
    theta: tuple[ThetaTerm, ...] = ()
    noise_power: tuple[float, float] = (0.0, 0.0)  # per channel, (N m)^2 s
    noise_sample_time: float = 0.01  # s
    delta_bias: tuple[float, float] = (0.0, 0.0)  # constant part of delta(t), N m

    @property
    def enabled(self) -> bool:
        return (
            bool(self.theta)
            or any(self.noise_power)
            or any(self.delta_bias)
            or self.w != (1.0, 1.0)
        )


PAPER_THETA = (
    ThetaTerm(state=0, channel=0, amplitude=0.1, omega=np.pi / 2),
    ThetaTerm(state=4, channel=1, amplitude=0.5, omega=np.pi / 4),
)


def theta_matrix(terms: tuple[ThetaTerm, ...], t: float) -> np.ndarray:
    """theta(t) of section 4 as a (6, 2) matrix."""
    th = np.zeros((6, 2))
    for term in terms:
        th[term.state, term.channel] += term.amplitude * np.sin(term.omega * t + term.phase)
    return th


@dataclass
class BandLimitedNoise:
    """delta(t): zero-order-held Gaussian samples, variance noise_power / sample_time."""

    noise_power: np.ndarray  # (2,)
    sample_time: float
    rng: np.random.Generator
    n_robots: int
    _value: np.ndarray = field(init=False)
    _next_sample_t: float = field(init=False)

    def __post_init__(self) -> None:
        self.noise_power = np.asarray(self.noise_power, dtype=float)
        self._value = np.zeros((self.n_robots, 2))
        self._next_sample_t = -np.inf  # no sample drawn yet
        self._std = np.sqrt(self.noise_power / self.sample_time)
        # Samples are drawn _BATCH at a time: the generator's stream is the same whether it is
        # drawn in one call or in many (a Generator keeps no spare normal), and so is each
        # product by the standard deviation; a batch's rows are converted to floats once.
        self._batch = np.zeros((0, self.n_robots, 2))
        self._batch_rows: list[list[list[float]]] | None = None
        self._index = 0  # of the next sample in the batch
        self._rows: list[list[float]] = []
        self._rows_of: np.ndarray | None = None  # the sample ``_rows`` was taken from

    def rows(self, t: float) -> list[list[float]]:
        """:meth:`__call__` as Python floats (the world's float step), converted once per
        batch of samples. Do not modify the lists."""
        if t >= self._next_sample_t - 1e-12:
            self(t)
        if self._rows_of is not self._value:  # a new sample (a view of its batch)
            if self._batch_rows is None:
                self._batch_rows = self._batch.tolist()
            self._rows, self._rows_of = self._batch_rows[self._index - 1], self._value
        return self._rows

    def __call__(self, t: float) -> np.ndarray:
        """The held sample at time t for every robot, shape (n_robots, 2)."""
        # A small tolerance so sample boundaries do not depend on float round-off.
        while t >= self._next_sample_t - 1e-12:
            if self._next_sample_t == -np.inf:
                self._next_sample_t = 0.0
            if self._index == len(self._batch):
                shape = (_BATCH, self.n_robots, 2)
                self._batch = self.rng.standard_normal(shape) * self._std
                self._batch_rows, self._index = None, 0
            self._value = self._batch[self._index]
            self._index += 1
            self._next_sample_t += self.sample_time
        return self._value
