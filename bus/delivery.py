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
everything sent before it has too. A waiter is woken once, by the arrival
that completes what it waits for (not by every message), so a lock-step tick
costs the plant one thread wake-up, not one per robot.

A perfect link (no fault can touch it) skips the injector's draws and the
heap: it is the common case, and this runs once per robot per tick.
"""

from __future__ import annotations

import heapq
import math
import operator
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Generic, TypeVar

from bus.faults import FaultInjector, LinkStats, link

T = TypeVar("T")

_EPS = 1e-9  # tick times are multiples of the control period computed in float
_NEVER = sys.maxsize  # a due tick later than any (an int: tick arithmetic stays in ints)

FaultRecord = tuple[str, str, str, float]  # (what, src, dst, t_send): loss, partition, duplicate


class _Source:
    """What an inbox knows of one sender: is its link perfect, its counters, its order."""

    __slots__ = ("perfect", "stats", "seq", "raw_tick")

    def __init__(self, perfect: bool, stats: LinkStats) -> None:
        self.perfect = perfect
        self.stats = stats
        self.seq = 0
        self.raw_tick = -1


class Inbox(Generic[T]):
    """The links of one channel into receiver ``dst`` and what has arrived on them."""

    def __init__(
        self, injector: FaultInjector, dst: str, period: float, min_latency: float = 0.0
    ) -> None:
        self.injector = injector
        self.dst = str(dst)
        self.period = period
        self.min_latency = min_latency
        self._latency_ticks = math.ceil(min_latency / period - _EPS)
        self._heap: list[tuple[int, float, str, int, T]] = []
        # Perfect links: what arrives is due at its own tick plus the minimum latency (in
        # ticks), kept in arrival order here instead of the heap (the common case); sorted
        # when released, which is the heap's order (the entries' keys are unique).
        self._now: list[tuple[int, float, str, int, T]] = []
        self._now_max = -1  # the latest and earliest due tick in _now
        self._now_min = _NEVER
        self._sources: dict[str, _Source] = {}
        self._faults: list[FaultRecord] = []
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._waiting = 0  # threads in wait_raw: only they need a notify
        # What the waiters still miss: (sources, min_tick) each; an arrival that empties
        # one wakes the waiters.
        self._awaited: list[tuple[set[str], int]] = []

    def _source(self, src: str) -> _Source:
        s = self._sources.get(src)
        if s is None:
            lk = link(src, self.dst)
            config = self.injector.config
            perfect = config.for_link(*lk).is_perfect() and not config.partitions
            s = self._sources[src] = _Source(perfect, self.injector.stats(*lk))
        return s

    def _due_tick(self, due: float) -> int:
        return math.ceil(due / self.period - _EPS)

    def offer(self, src: str, tick: int, t_send: float, item: T) -> None:
        """A message as it arrives: faults decide if and when it is delivered."""
        with self._lock:
            self._take(src, tick, t_send, item)

    def offer_local(self, src: str, tick: int, t_send: float, item: T) -> None:
        """:meth:`offer` where no other thread offers or releases (the in-process runner):
        the same, without taking the lock."""
        self._take(src, tick, t_send, item)

    def _take(self, src: str, tick: int, t_send: float, item: T) -> None:
        """The body of :meth:`offer` (the lock held, or not needed)."""
        s = self._sources.get(src) or self._source(src)
        if s.perfect:
            s.stats.sent += 1
            due_tick = tick + self._latency_ticks
            self._now.append((due_tick, t_send, src, 2 * s.seq, item))
            if due_tick > self._now_max:
                self._now_max = due_tick
            if due_tick < self._now_min:
                self._now_min = due_tick
        else:
            times = self.injector.on_send(src, self.dst, t_send)
            for copy, due in enumerate(times):
                due_tick = self._due_tick(max(due, t_send + self.min_latency))
                heapq.heappush(self._heap, (due_tick, t_send, src, 2 * s.seq + copy, item))
            if len(times) != 1:
                self._record_fault(src, t_send, bool(times))
        s.seq += 1
        if tick > s.raw_tick:
            s.raw_tick = tick
        if self._waiting:
            self._arrived(src, tick)

    def offer_release(self, src: str, tick: int, t_send: float, item: T, now: float) -> list:
        """:meth:`offer` then :meth:`release` at ``now``, in one call (the in-process runner
        hands a reading over and ticks at once). An empty inbox and a perfect link without
        latency (the common case) take a short path with the same counts and result;
        anything else is the two calls."""
        if self.deliver_now(src, tick, t_send, now):
            return [(src, item)]
        self.offer(src, tick, t_send, item)
        return self.release(now)

    def deliver_now(self, src: str, tick: int, t_send: float, now: float) -> bool:
        """Count a message of ``tick`` as delivered at once, as :meth:`offer` then
        :meth:`release` at ``now`` would: on a perfect link without latency into an empty
        inbox that nobody waits on, for a tick due by ``now`` (the caller hands it on). False:
        nothing was done (offer it). Only where no other thread offers or releases (the
        in-process runner): it takes no lock."""
        s = self._sources.get(src) or self._source(src)
        if not s.perfect or self._heap or self._now or self._waiting or self._latency_ticks:
            return False
        period = self.period
        if tick > math.ceil(now / period - _EPS):
            return False
        st = s.stats
        st.sent += 1
        st.delivered += 1
        s.seq += 1
        if tick > s.raw_tick:
            s.raw_tick = tick
        st.delays.append(tick * period - t_send)
        return True

    def _arrived(self, src: str, tick: int) -> None:
        """Wake the waiters if ``src`` at ``tick`` was the last source one of them missed."""
        for left, min_tick in self._awaited:
            if tick >= min_tick and src in left:
                left.discard(src)
                if not left:
                    self._cond.notify_all()
                    return

    def _record_fault(self, src: str, t_send: float, duplicated: bool) -> None:
        if duplicated:
            what = "duplicate"
        else:
            lk = (src, self.dst)
            cut = any(p.cuts(lk, t_send) for p in self.injector.config.partitions)
            what = "partition" if cut else "loss"
        self._faults.append((what, src, self.dst, t_send))

    def release(self, now: float) -> list[tuple[str, T]]:
        """``(sender, message)`` due at the tick whose time is ``now``, in a fixed order."""
        heap = self._heap
        if not heap and not self._now:
            return []
        tick = math.ceil(now / self.period - _EPS)  # _due_tick, inlined: once per tick
        with self._lock:
            if not heap:  # perfect links only
                if self._now_max <= tick:
                    return self._release_now()
                if self._now_min > tick:
                    return []
                return self._release_now(tick)
            if self._now:  # mixed: through the heap, in the one fixed order
                for entry in self._now:
                    heapq.heappush(heap, entry)
                self._now = []
                self._now_max, self._now_min = -1, _NEVER
            out: list[tuple[str, T]] = []
            while heap and heap[0][0] <= tick:
                due_tick, t_send, src, _, item = heapq.heappop(heap)
                st = self._sources[src].stats
                st.delivered += 1
                st.delays.append(due_tick * self.period - t_send)
                out.append((src, item))
        return out

    def _release_now(self, tick: int | None = None) -> list[tuple[str, T]]:
        """What in ``_now`` is due at ``tick`` (None: all of it), in the fixed order."""
        now = self._now
        if tick is None:
            self._now, self._now_max, self._now_min = [], -1, _NEVER
        else:
            later = [e for e in now if e[0] > tick]
            now = [e for e in now if e[0] <= tick]
            self._now = later
            self._now_max = max(e[0] for e in later)
            self._now_min = min(e[0] for e in later)
        if len(now) == 1:  # one sender (a reading): the loop below for one entry
            due_tick, t_send, src, _, item = now[0]
            st = self._sources[src].stats
            st.delivered += 1
            st.delays.append(due_tick * self.period - t_send)
            return [(src, item)]
        _sort(now)
        sources = self._sources
        out = []
        for due_tick, t_send, src, _, item in now:
            st = sources[src].stats
            st.delivered += 1
            st.delays.append(due_tick * self.period - t_send)
            out.append((src, item))
        return out

    def pending(self) -> int:
        """Copies held, not yet due."""
        with self._cond:
            return len(self._heap) + len(self._now)

    def take_faults(self) -> list[FaultRecord]:
        """The faults injected since the last call (for telemetry)."""
        with self._cond:
            out, self._faults = self._faults, []
        return out

    def raw_tick(self, src: str) -> int:
        """The newest tick that arrived from ``src`` before faults (-1: none)."""
        with self._cond:
            s = self._sources.get(str(src))
            return -1 if s is None else s.raw_tick

    def wait_raw(
        self,
        sources: Iterable[str],
        min_tick: int,
        timeout: float,
        alive: Callable[[], set[str]] | None = None,
    ) -> set[str]:
        """Wait until every source has sent a message of tick >= ``min_tick`` (lock-step).

        Sources ``alive()`` no longer reports are not waited for (it is asked
        again on every :meth:`wake`). Returns the sources still missing when
        ``timeout`` passed (empty: all arrived).
        """
        wanted = {str(s) for s in sources}
        srcs = self._sources

        def missing() -> set[str]:
            live = wanted if alive is None else wanted & alive()
            return {s for s in live if s not in srcs or srcs[s].raw_tick < min_tick}

        deadline = time.monotonic() + timeout
        with self._cond:
            left = missing()
            if not left or timeout <= 0:
                return left
            entry = (left, min_tick)
            self._awaited.append(entry)
            self._waiting += 1
            try:
                while True:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                    now_missing = missing()  # also after a wake(): who is alive may have changed
                    left.clear()
                    left.update(now_missing)
                    if not left:
                        break
            finally:
                self._waiting -= 1
                # by the set's identity: compiled by mypyc, a tuple is boxed anew each time
                self._awaited = [e for e in self._awaited if e[0] is not left]
            return missing()

    def wake(self) -> None:
        """Make a waiter re-check (e.g. when a sender is reported gone)."""
        with self._cond:
            self._cond.notify_all()


_BY_SENDER = operator.itemgetter(2)  # an entry's sender (C: no Python call per key)


def _sort(entries: list[tuple[int, float, str, int, T]]) -> None:
    """Sort ``_now``'s entries (due tick, send time, sender, order, message) as tuples.

    Where every entry is of one due tick and one send time, from a sender each (the
    shares of one tick: the common case), by sender only: the same order, as the keys are
    unique, without comparing the equal first items of every pair (100 k instructions
    per release for the 49 shares of a team of 50)."""
    due, t_send = entries[0][0], entries[0][1]
    senders = set()
    for e in entries:
        if e[0] != due or e[1] != t_send:
            entries.sort()
            return
        senders.add(e[2])
    if len(senders) == len(entries):
        entries.sort(key=_BY_SENDER)
    else:
        entries.sort()
