"""The receiving end of faulty links, in simulated time: one :class:`Inbox` per receiver and channel.

Both runners use it, so they deliver the same messages at the same ticks:

* ``offer`` takes a message as it arrives (any thread, the raw arrival) and
  asks the fault injector whether and when it is delivered;
* ``release(now)`` returns what is due at the tick ``now``, in a fixed order
  (delivery tick, send time, sender, then send order on the link), so the
  result never depends on the order in which links happened to arrive.

A message sent at ``t_send`` with injected delay ``d`` is delivered at the first
tick at or after ``t_send + max(d, min_latency)``: ``min_latency`` is 0 for
readings and commands (used in the tick they are sent) and one control period
for shares (a share sent at tick k is read at tick k + 1 at the earliest).
The delay counted for a delivery is that tick's time minus ``t_send``: the
simulated delay, the same in both runners.

For lock-step runs the inbox also tracks the newest *raw* tick per sender
(before faults), so a receiver can wait until every sender has sent what it
must hear (:meth:`wait_raw`): links are FIFO, so once tick k has arrived
everything sent before it has too.
"""

from __future__ import annotations

import heapq
import math
import threading
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

from bus.faults import FaultInjector, link

T = TypeVar("T")

_EPS = 1e-9  # tick times are multiples of the control period computed in float

FaultRecord = tuple[str, str, str, float]  # (what, src, dst, t_send): loss, partition, duplicate


class Inbox(Generic[T]):
    """The links of one channel into receiver ``dst`` and what has arrived on them."""

    def __init__(
        self, injector: FaultInjector, dst: str, period: float, min_latency: float = 0.0
    ) -> None:
        self.injector = injector
        self.dst = str(dst)
        self.period = period
        self.min_latency = min_latency
        self._heap: list[tuple[int, float, str, int, T]] = []
        self._seq: dict[str, int] = {}
        self._raw_tick: dict[str, int] = {}
        self._faults: list[FaultRecord] = []
        self._perfect: dict[str, bool] = {}
        self._cond = threading.Condition()

    def _due_tick(self, due: float) -> int:
        return math.ceil(due / self.period - _EPS)

    def offer(self, src: str, tick: int, t_send: float, item: T) -> None:
        """A message as it arrives: faults decide if and when it is delivered."""
        lk = link(src, self.dst)
        src = lk[0]
        perfect = self._perfect.get(src)
        if perfect is None:
            perfect = self._perfect[src] = self.injector.config.for_link(*lk).is_perfect() and not (
                self.injector.config.partitions
            )
        if perfect:
            self.injector.stats(*lk).sent += 1  # counted like any other link
            times = [t_send]
        else:
            times = self.injector.on_send(src, self.dst, t_send)
        with self._cond:
            seq = self._seq.get(src, 0)
            self._seq[src] = seq + 1
            for copy, due in enumerate(times):
                due_tick = self._due_tick(max(due, t_send + self.min_latency))
                heapq.heappush(self._heap, (due_tick, t_send, src, 2 * seq + copy, item))
            if len(times) != 1:
                if times:
                    what = "duplicate"
                else:
                    cut = any(p.cuts(lk, t_send) for p in self.injector.config.partitions)
                    what = "partition" if cut else "loss"
                self._faults.append((what, src, self.dst, t_send))
            if tick > self._raw_tick.get(src, -1):
                self._raw_tick[src] = tick
            self._cond.notify_all()

    def release(self, now: float) -> list[tuple[str, T]]:
        """``(sender, message)`` due at the tick whose time is ``now``, in a fixed order."""
        tick = self._due_tick(now)
        out: list[tuple[str, T]] = []
        with self._cond:
            heap = self._heap
            while heap and heap[0][0] <= tick:
                due_tick, t_send, src, _, item = heapq.heappop(heap)
                self.injector.record_delivery(src, self.dst, due_tick * self.period - t_send)
                out.append((src, item))
        return out

    def pending(self) -> int:
        """Copies held, not yet due."""
        with self._cond:
            return len(self._heap)

    def take_faults(self) -> list[FaultRecord]:
        """The faults injected since the last call (for telemetry)."""
        with self._cond:
            out, self._faults = self._faults, []
        return out

    def raw_tick(self, src: str) -> int:
        """The newest tick that arrived from ``src`` before faults (-1: none)."""
        with self._cond:
            return self._raw_tick.get(str(src), -1)

    def wait_raw(
        self,
        sources: Iterable[str],
        min_tick: int,
        timeout: float,
        alive: Callable[[], set[str]] | None = None,
    ) -> set[str]:
        """Wait until every source has sent a message of tick >= ``min_tick`` (lock-step).

        Sources ``alive()`` no longer reports are not waited for. Returns the
        sources still missing when ``timeout`` passed (empty: all arrived).
        """
        wanted = {str(s) for s in sources}

        def missing() -> set[str]:
            live = wanted if alive is None else wanted & alive()
            return {s for s in live if self._raw_tick.get(s, -1) < min_tick}

        with self._cond:
            self._cond.wait_for(lambda: not missing(), timeout)
            return missing()

    def wake(self) -> None:
        """Make a waiter re-check (e.g. when a sender is reported gone)."""
        with self._cond:
            self._cond.notify_all()
