"""Seeded fault injection per directed link, on every channel (pure Python, no Zenoh).

A run has three channels, each a set of directed links named by their endpoints:

* ``sensor``  plant -> agent i   (``"plant" -> "i"``): the robot's readings;
* ``command`` agent i -> plant   (``"i" -> "plant"``): its wheel torques;
* ``share``   agent i -> agent j (``"i" -> "j"``): what neighbours tell each other.

The injector decides, for each message sent on a link, when (and how many
times) it is delivered::

    times = injector.on_send(src, dst, t_send)   # [] dropped, [t] one, [t1, t2] duplicated

Faults per link (defaults per channel, overrides per link):

* independent loss with probability ``loss``;
* bursty Gilbert-Elliott loss: a two-state chain (good/bad) stepped once per
  message, losing with ``loss_in_good`` / ``loss_in_bad``;
* delay ``delay_s`` plus jitter (``uniform`` in [-jitter, +jitter] or
  ``normal`` with sd ``jitter``), total clamped at 0 so it is never negative;
* duplication with probability ``duplicate`` (each copy gets its own delay);
* reordering: with probability ``reorder`` a copy gets ``reorder_delay_s``
  extra, so messages sent after it overtake it;
* partitions: some links (or every link of some channels) cut for sends in
  ``[start_s, end_s)``.

Process faults (agents that crash and restart, or pause) are part of the same
configuration (:class:`Crash`, :class:`Pause`) but carried out by the runners.

Repeatability: every link has its own random streams, seeded from
``(seed, src, dst, incarnation)`` through a stable hash, and each fault has its
own stream. A link's decisions depend only on the seed and on how many
messages that link has carried: not on how links interleave, on which process
evaluates them, nor on whether other faults are switched on. That is why
faults are applied where messages are received (see :mod:`bus.delivery`).
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import math
import random
import threading
from array import array
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

T = TypeVar("T")
Id = int | str
Link = tuple[str, str]

PLANT = "plant"
CHANNELS = ("sensor", "command", "share")
JITTER_KINDS = ("uniform", "normal")


def endpoint_id(who: Id) -> str:
    """Normalise an agent number or name to the str used for links."""
    if isinstance(who, bool) or not isinstance(who, int | str) or who == "":
        raise ValueError(f"link endpoint must be an int or a name, got {who!r}")
    return str(who)


def link(src: Id, dst: Id) -> Link:
    """The normalised directed link ``src -> dst``."""
    return endpoint_id(src), endpoint_id(dst)


def link_name(lk: Link) -> str:
    """``"src->dst"``, the spelling used in JSON summaries."""
    return f"{lk[0]}->{lk[1]}"


def channel_of(lk: Link) -> str:
    """The channel a link belongs to: its endpoints say it."""
    if lk[0] == PLANT:
        return "sensor"
    if lk[1] == PLANT:
        return "command"
    return "share"


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott loss: a good/bad chain stepped once per message."""

    p_good_to_bad: float
    p_bad_to_good: float
    loss_in_good: float = 0.0
    loss_in_bad: float = 1.0

    def stationary_bad(self) -> float:
        """Long-run fraction of messages sent in the bad state."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return 0.0 if total == 0 else self.p_good_to_bad / total

    def stationary_loss(self) -> float:
        """Long-run loss rate of the chain alone."""
        bad = self.stationary_bad()
        return bad * self.loss_in_bad + (1 - bad) * self.loss_in_good


@dataclass(frozen=True)
class LinkFaults:
    """The faults of one directed link (all zero: a perfect link)."""

    loss: float = 0.0
    burst: Burst | None = None
    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter: str = "uniform"
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.05

    def is_perfect(self) -> bool:
        """True when this link neither loses, delays, duplicates nor reorders."""
        return (
            self.loss == 0
            and self.burst is None
            and self.delay_s == 0
            and self.jitter_s == 0
            and self.duplicate == 0
            and self.reorder == 0
        )


PERFECT = LinkFaults()


@dataclass(frozen=True)
class Partition:
    """Links cut for sends in ``[start_s, end_s)``.

    ``links`` names the links cut; ``links=None`` cuts every link of ``channels``
    (by default the share channel: a network partition between robots, while
    each robot's own sensors and actuators keep working).
    """

    start_s: float
    end_s: float
    links: frozenset[Link] | None = None
    channels: frozenset[str] = frozenset({"share"})

    def cuts(self, lk: Link, t: float) -> bool:
        """Whether a message sent on ``lk`` at ``t`` is lost to this partition."""
        if not self.start_s <= t < self.end_s:
            return False
        return lk in self.links if self.links is not None else channel_of(lk) in self.channels


def first_tick(t: float, period: float) -> int:
    """The first control tick at or after time ``t``: when a scheduled crash or pause takes
    effect (formation.loop.schedule), the first a partition can cut; the scenario reader
    refuses any of them that would start after the run's last tick."""
    return math.ceil(t / period - 1e-9)


@dataclass(frozen=True)
class Crash:
    """Agent ``agent``'s process dies at ``at_s``; restarted after ``down_s`` (None: never)."""

    agent: int
    at_s: float
    down_s: float | None = None


@dataclass(frozen=True)
class Pause:
    """Agent ``agent``'s process is frozen (SIGSTOP) at ``at_s`` for ``pause_s`` seconds."""

    agent: int
    at_s: float
    pause_s: float


@dataclass(frozen=True)
class FaultConfig:
    """All fault settings of a run.

    ``channels`` holds the default faults of each channel ("sensor",
    "command", "share"; a channel not listed is perfect), ``links`` per-link
    overrides, ``partitions`` cut windows, ``crashes`` and ``pauses`` the
    scheduled process faults. ``seed`` pins the fault streams; ``None`` (the
    default) derives them from the run seed (:meth:`resolved`).
    """

    seed: int | None = None
    channels: Mapping[str, LinkFaults] = field(default_factory=dict)
    links: Mapping[Link, LinkFaults] = field(default_factory=dict)
    partitions: tuple[Partition, ...] = ()
    crashes: tuple[Crash, ...] = ()
    pauses: tuple[Pause, ...] = ()

    def for_link(self, src: Id, dst: Id) -> LinkFaults:
        """The faults of ``src -> dst``: its override, else its channel's default."""
        lk = link(src, dst)
        found = self.links.get(lk)
        return found if found is not None else self.channels.get(channel_of(lk), PERFECT)

    def is_noop(self) -> bool:
        """True when no message is ever lost, delayed or duplicated."""
        return (
            all(lf.is_perfect() for lf in self.channels.values())
            and all(lf.is_perfect() for lf in self.links.values())
            and not self.partitions
        )

    def channel_is_perfect(self, channel: str) -> bool:
        """True when no link of ``channel`` is ever faulty."""
        return (
            self.channels.get(channel, PERFECT).is_perfect()
            and all(lf.is_perfect() for lk, lf in self.links.items() if channel_of(lk) == channel)
            and not any(
                (p.links is None and channel in p.channels)
                or (p.links is not None and any(channel_of(lk) == channel for lk in p.links))
                for p in self.partitions
            )
        )

    def resolved(self, run_seed: int) -> int:
        """The fault seed actually used: the pinned one, else derived from the run seed."""
        if self.seed is not None:
            return self.seed
        digest = hashlib.blake2b(f"faults\x1f{run_seed}".encode(), digest_size=4).digest()
        return int.from_bytes(digest, "little")


def _stream_seed(seed: int, src: str, dst: str, stream: str, incarnation: int) -> int:
    # Python's hash() is salted per process; blake2b is stable everywhere.
    text = f"{seed}\x1f{src}\x1f{dst}\x1f{stream}\x1f{incarnation}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little")


class _LinkState:
    """Random streams and Gilbert-Elliott state of one directed link."""

    def __init__(self, seed: int, lk: Link, faults: LinkFaults, incarnation: int) -> None:
        src, dst = lk
        self.faults = faults
        self.bad = False
        names = ("loss", "burst_step", "burst_loss", "dup", "delay", "reorder")
        self.rng = {n: random.Random(_stream_seed(seed, src, dst, n, incarnation)) for n in names}

    def lost(self) -> bool:
        """Draw this message's loss; always consumes the same draws."""
        f = self.faults
        lost = self.rng["loss"].random() < f.loss
        step = self.rng["burst_step"].random()
        u = self.rng["burst_loss"].random()
        if f.burst is None:
            return lost
        b = f.burst
        self.bad = (step >= b.p_bad_to_good) if self.bad else (step < b.p_good_to_bad)
        return lost or u < (b.loss_in_bad if self.bad else b.loss_in_good)

    def copies(self) -> int:
        """1, or 2 when duplicated."""
        return 2 if self.rng["dup"].random() < self.faults.duplicate else 1

    def delay(self) -> float:
        """One copy's delay (never negative)."""
        f = self.faults
        u = self.rng["delay"]
        jit = (
            u.gauss(0.0, 1.0) * f.jitter_s
            if f.jitter == "normal"
            else u.uniform(-1.0, 1.0) * f.jitter_s
        )
        extra = f.reorder_delay_s if self.rng["reorder"].random() < f.reorder else 0.0
        return max(0.0, f.delay_s + jit) + extra


COUNTS = ("sent", "delivered", "dropped", "partitioned", "duplicated", "out_of_range")


class LinkStats:
    """Counts for one directed link, and the delays observed at delivery."""

    def __init__(self) -> None:
        self.sent = 0  # messages seen by the injector
        self.dropped = 0  # of which lost (loss, burst or partition)
        self.partitioned = 0  # of the dropped, lost to a partition
        self.duplicated = 0  # messages delivered twice
        self.delivered = 0  # copies released to the receiver
        self.out_of_range = 0  # copies not delivered: the receiver was beyond range
        self.delays = array("d")
        self.reported = 0  # delays already reported by telemetry (it reports the new ones)

    def record_delivery(self, delay: float) -> None:
        """Count one delivered copy, ``delay`` = delivery time - send time."""
        self.delivered += 1
        self.delays.append(delay)

    def delay_summary(self) -> dict[str, float | None]:
        """Median, 99th percentile and max of the observed delays (s)."""
        return delay_summary(self.delays)

    def counts(self) -> list[int]:
        """The counters alone, in the order of ``COUNTS`` (cheap: no sort of the delays)."""
        return [self.sent, self.delivered, self.dropped, self.partitioned, self.duplicated,
                self.out_of_range]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return link_summary(self.counts(), self.delays)


def link_summary(counts: Sequence[int], delays: Sequence[float]) -> dict[str, Any]:
    """A link's JSON-ready summary from its counts (in the order of ``COUNTS``) and the
    delays observed on it: what :meth:`LinkStats.to_dict` gives (the journal's reader
    rebuilds it from the counts and delays a journal holds)."""
    return {**dict(zip(COUNTS, counts, strict=True)), **delay_summary(delays)}


def delay_summary(delays: Sequence[float]) -> dict[str, float | None]:
    """Median, 99th percentile and max of ``delays`` (s); None when there are none."""
    if not len(delays):
        return {"median_s": None, "p99_s": None, "max_s": None}
    med, p99, top = delay_quantiles(delays)
    return {"median_s": med, "p99_s": p99, "max_s": top}


def delay_quantiles(delays: Sequence[float]) -> tuple[float, float, float]:
    """(median, 99th percentile, max) of at least one delay, as in :func:`delay_summary`."""
    d = sorted(delays)
    return _quantile(d, 0.5), _quantile(d, 0.99), d[-1]


def link_totals(per_link: Mapping[str, Mapping[str, Any]]) -> dict[str, int]:
    """The counts of :meth:`LinkStats.to_dict` summed over links (from any process)."""
    return {k: sum(d.get(k, 0) for d in per_link.values()) for k in COUNTS}


def _quantile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated quantile of an already sorted list."""
    pos = q * (len(sorted_values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


class FaultInjector:
    """Decides delivery times per message for the links into one process.

    ``seed`` is the resolved fault seed (:meth:`FaultConfig.resolved`);
    ``incarnation`` tells a restarted receiver's links from its first life's,
    so a restarted agent does not replay the losses it saw at start-up.
    Thread-safe: ``on_send`` may be called from Zenoh's callback threads.
    """

    def __init__(self, config: FaultConfig | None = None, seed: int = 0) -> None:
        self.config = config or FaultConfig()
        self.seed = seed
        self._links: dict[Link, _LinkState] = {}
        self._stats: dict[Link, LinkStats] = {}
        self._incarnation: dict[str, int] = {}
        self._lock = threading.Lock()

    def restart(self, dst: Id, incarnation: int) -> None:
        """Fresh random streams for the links into ``dst`` (its counters carry on)."""
        dst = endpoint_id(dst)
        with self._lock:
            self._incarnation[dst] = incarnation
            for lk in [lk for lk in self._links if lk[1] == dst]:
                del self._links[lk]

    def on_send(self, src: Id, dst: Id, t_send: float) -> list[float]:
        """Delivery times of a message sent ``src -> dst`` at ``t_send``.

        ``[]``: dropped; ``[t]``: delivered once; two times: duplicated.
        """
        lk = link(src, dst)
        with self._lock:
            state = self._state(lk)
            stats = self._stats_for(lk)
            stats.sent += 1
            # Draw everything first so a link's streams advance the same way
            # whatever the outcome (partitions do not shift later decisions).
            lost = state.lost()
            n = state.copies()
            times = sorted(t_send + state.delay() for _ in range(n))
            if any(p.cuts(lk, t_send) for p in self.config.partitions):
                stats.dropped += 1
                stats.partitioned += 1
                return []
            if lost:
                stats.dropped += 1
                return []
            stats.duplicated += n - 1
            return times

    def record_delivery(self, src: Id, dst: Id, delay: float) -> None:
        """Count one copy delivered on ``src -> dst`` after ``delay`` seconds."""
        with self._lock:
            self._stats_for(link(src, dst)).record_delivery(delay)

    def record_out_of_range(self, src: Id, dst: Id) -> None:
        """Count one copy that reached a receiver beyond the communication range."""
        with self._lock:
            self._stats_for(link(src, dst)).out_of_range += 1

    def stats(self, src: Id, dst: Id) -> LinkStats:
        """The counters of ``src -> dst`` (created empty if unseen)."""
        with self._lock:
            return self._stats_for(link(src, dst))

    def all_stats(self) -> dict[Link, LinkStats]:
        """Counters of every link seen so far."""
        with self._lock:
            return dict(self._stats)

    def links_dict(self) -> dict[str, dict[str, Any]]:
        """JSON-ready counters per link, ``"src->dst"`` sorted."""
        return {link_name(lk): s.to_dict() for lk, s in sorted(self.all_stats().items())}

    def _state(self, lk: Link) -> _LinkState:
        state = self._links.get(lk)
        if state is None:
            incarnation = self._incarnation.get(lk[1], 0)
            state = _LinkState(self.seed, lk, self.config.for_link(*lk), incarnation)
            self._links[lk] = state
        return state

    def _stats_for(self, lk: Link) -> LinkStats:
        stats = self._stats.get(lk)
        if stats is None:
            stats = self._stats[lk] = LinkStats()
        return stats


@dataclass(order=True)
class _Held(Generic[T]):
    due: float
    seq: int
    t_send: float = field(compare=False)
    src: Id = field(compare=False)
    item: T = field(compare=False)


class DelayQueue(Generic[T]):
    """Holds items until their delivery time; releases them in time order.

    Ties release in insertion order. Thread-safe, never blocks.
    """

    def __init__(self) -> None:
        self._heap: list[_Held[T]] = []
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def push(self, due: float, item: T, *, t_send: float = math.nan, src: Id = "") -> None:
        """Hold ``item`` until ``due``."""
        with self._lock:
            heapq.heappush(self._heap, _Held(due, next(self._seq), t_send, src, item))

    def pop_due(self, now: float) -> list[_Held[T]]:
        """Remove and return everything due at ``now`` (``due <= now``), earliest first."""
        out: list[_Held[T]] = []
        with self._lock:
            while self._heap and self._heap[0].due <= now:
                out.append(heapq.heappop(self._heap))
        return out

    def next_due(self) -> float | None:
        """The earliest delivery time held, or None if empty."""
        with self._lock:
            return self._heap[0].due if self._heap else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._heap)


def describe(fc: FaultConfig, seed: int | None = None) -> dict[str, Any]:
    """The injected faults as JSON: per channel, per link, partitions, process faults."""

    def lf(f: LinkFaults) -> dict[str, Any]:
        out: dict[str, Any] = {"loss": f.loss, "delay_s": f.delay_s, "jitter_s": f.jitter_s,
                               "jitter": f.jitter, "duplicate": f.duplicate, "reorder": f.reorder,
                               "reorder_delay_s": f.reorder_delay_s}  # fmt: skip
        if f.burst is not None:
            b = f.burst
            out["burst"] = {"p_good_to_bad": b.p_good_to_bad, "p_bad_to_good": b.p_bad_to_good,
                            "loss_in_good": b.loss_in_good, "loss_in_bad": b.loss_in_bad}  # fmt: skip
        return out

    return {
        "noop": fc.is_noop(),
        "seed": seed if seed is not None else fc.seed,
        "seed_pinned": fc.seed is not None,
        "channels": {c: lf(fc.channels.get(c, PERFECT)) for c in CHANNELS},
        "links": {link_name(k): lf(v) for k, v in sorted(fc.links.items())},
        "partitions": [
            {
                "start_s": p.start_s,
                "end_s": p.end_s,
                "links": "all" if p.links is None else sorted([list(k) for k in p.links]),
                "channels": sorted(p.channels),
            }
            for p in fc.partitions
        ],
        "crashes": [{"agent": c.agent, "at_s": c.at_s, "down_s": c.down_s} for c in fc.crashes],
        "pauses": [{"agent": p.agent, "at_s": p.at_s, "pause_s": p.pause_s} for p in fc.pauses],
    }
