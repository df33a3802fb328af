"""How neighbour shares reach an agent: through the fault injector, in simulated time.

One :class:`ShareInbox` per receiving agent, used by the in-process runner
and by the agent process alike, so both deliver the same messages at the
same ticks. A share sent at time t_s with injected delay d is delivered at
the first tick whose time is >= t_s + max(d, Ts): a message always takes at
least one control tick, as a share sent at tick k cannot be read by a
neighbour computing tick k too. With no faults this is "every share sent at
tick k is read at tick k + 1".
"""

from __future__ import annotations

import threading

from bus.faults import DelayQueue, FaultInjector
from bus.messages import NeighbourShare

_EPS = 1e-9  # tick times are multiples of Ts computed in float


class ShareInbox:
    """The faulty links into agent ``dst`` and what has arrived on them."""

    def __init__(self, dst: int, injector: FaultInjector, min_latency: float):
        self.dst = dst
        self.injector = injector
        self.min_latency = min_latency
        self.queue: DelayQueue[NeighbourShare] = DelayQueue()
        self._raw_tick: dict[int, int] = {}  # newest tick seen per source, before faults
        self._cond = threading.Condition()
        self._faults: list[tuple[str, int, int, float]] = []  # (what, src, dst, t_send)

    def offer(self, share: NeighbourShare) -> None:
        """A share as it arrives (any thread): faults decide if and when it is delivered."""
        src = share.agent_id
        times = self.injector.on_send(src, self.dst, share.t)
        for due in times:
            due = max(due, share.t + self.min_latency)
            self.queue.push(due, share, t_send=share.t, src=src)
        if len(times) != 1:
            lk = (str(src), str(self.dst))
            cut = any(p.cuts(lk, share.t) for p in self.injector.config.partitions)
            what = "duplicate" if times else ("partition" if cut else "loss")
            with self._cond:
                self._faults.append((what, src, self.dst, share.t))
        with self._cond:
            if share.tick > self._raw_tick.get(src, -1):
                self._raw_tick[src] = share.tick
            self._cond.notify_all()

    def release(self, now: float) -> list[NeighbourShare]:
        """The shares due at time ``now``, earliest first; records their delays."""
        held = self.queue.pop_due(now + _EPS)
        for h in held:
            self.injector.record_delivery(h.src, self.dst, now - h.t_send)
        return [h.item for h in held]

    def take_faults(self) -> list[tuple[str, int, int, float]]:
        """The faults injected since the last call (for telemetry)."""
        with self._cond:
            out, self._faults = self._faults, []
        return out

    def wait_raw(self, sources, min_tick: int, timeout: float, alive=None) -> set[int]:
        """Wait until every source has sent a share of tick >= ``min_tick`` (lock-step).

        Sources ``alive()`` no longer reports are not waited for. Returns the
        sources still missing when ``timeout`` passed (empty: all arrived).
        """

        def missing() -> set[int]:
            live = set(sources) if alive is None else set(sources) & alive()
            return {s for s in live if self._raw_tick.get(s, -1) < min_tick}

        with self._cond:
            self._cond.wait_for(lambda: not missing(), timeout)
            return missing()

    def wake(self) -> None:
        """Make a waiter re-check (e.g. when a neighbour is reported gone)."""
        with self._cond:
            self._cond.notify_all()
