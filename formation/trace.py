"""Per-tick timestamps of a distributed run (``FORMATION_TRACE=FOLDER``), to see where a tick's
time goes: each process marks publish, receive and compute times into preallocated arrays and
writes them when it ends; ``benchmarks/trace_ticks.py`` merges them."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

TRACE_ENV = "FORMATION_TRACE"  # a folder: every process writes its per-tick timestamps there

PLANT_MARKS = ("start", "built", "sent", "woke", "stepped")
P_START, P_BUILT, P_SENT, P_WOKE, P_STEPPED = range(len(PLANT_MARKS))
AGENT_MARKS = ("received", "ready", "computed", "command_sent", "share_sent")
A_RECEIVED, A_READY, A_COMPUTED, A_COMMAND_SENT, A_SHARE_SENT = range(len(AGENT_MARKS))


class TickTrace:
    """Per-tick timestamps of one process, for ``benchmarks/trace_ticks.py``.

    ``time.perf_counter_ns`` is CLOCK_MONOTONIC on Linux: one clock for every
    process of the machine, so the files of a run merge into one timeline.
    The arrays are allocated up front (a mark is one clock read and one
    store) and written as ``<folder>/<name>.npz`` by :meth:`dump`.
    ``per_agent`` columns hold one timestamp per tick and robot (the plant's
    reading publications and command arrivals).
    """

    def __init__(self, folder: Path, name: str, ticks: int, marks: tuple[str, ...],
                 per_agent: tuple[str, ...] = (), n: int = 0) -> None:  # fmt: skip
        self.path = Path(folder) / f"{name}.npz"
        self.ticks = ticks
        self.marks = marks
        self.t = np.zeros((ticks + 1, len(marks)), np.int64)
        self.per_agent = {c: np.zeros((ticks + 1, n), np.int64) for c in per_agent}
        self.cpu_ns = np.zeros(2, np.int64)  # process CPU time at the first and the last tick

    @classmethod
    def from_env(cls, name: str, ticks: int, marks: tuple[str, ...],
                 per_agent: tuple[str, ...] = (), n: int = 0) -> TickTrace | None:  # fmt: skip
        folder = os.environ.get(TRACE_ENV)
        if not folder:
            return None
        Path(folder).mkdir(parents=True, exist_ok=True)
        return cls(Path(folder), name, ticks, marks, per_agent, n)

    def mark(self, tick: int, column: int) -> None:
        """The time now, as mark ``column`` of ``tick``."""
        if 0 <= tick <= self.ticks:
            self.t[tick, column] = time.perf_counter_ns()

    def mark_once(self, tick: int, column: int) -> None:
        """:meth:`mark`, unless ``tick`` has that mark already (a reading sent again)."""
        if 0 <= tick <= self.ticks and not self.t[tick, column]:
            self.t[tick, column] = time.perf_counter_ns()

    def cpu(self, which: int) -> None:
        """The process's CPU time now: 0 at the start of the ticks, 1 at their end."""
        self.cpu_ns[which] = time.process_time_ns()

    def mark_first(self, name: str, tick: int, agent: int) -> None:
        """The time now in ``per_agent[name]`` of ``tick`` and ``agent``, unless set already."""
        a = self.per_agent[name]
        if 0 <= tick <= self.ticks and 0 <= agent < a.shape[1] and not a[tick, agent]:
            a[tick, agent] = time.perf_counter_ns()

    def dump(self) -> None:
        # allow_pickle named so that **per_agent cannot fill it; every array is numeric or text.
        np.savez(self.path, marks=np.array(self.marks), t=self.t, cpu_ns=self.cpu_ns,
                 allow_pickle=False, **self.per_agent)  # fmt: skip


# -- the plant -----------------------------------------------------------------------------
