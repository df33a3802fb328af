"""Seeded, per-directed-link network fault injection (pure Python, no Zenoh).

The injector decides, for each message sent on a directed link ``src -> dst``,
when (and how many times) it is delivered::

    times = injector.on_send(src, dst, t_send)   # [] dropped, [t] one, [t1, t2] duplicated

Faults per link (each link may override the defaults):

* independent loss with probability ``loss``;
* bursty Gilbert-Elliott loss: a two-state chain (good/bad) stepped once per
  message, losing with ``loss_in_good`` / ``loss_in_bad``;
* delay ``delay_s`` plus jitter (``uniform`` in [-jitter, +jitter] or
  ``normal`` with sd ``jitter``), total clamped at 0 so it is never negative;
* duplication with probability ``duplicate`` (each copy gets its own delay);
* reordering: with probability ``reorder`` a copy gets ``reorder_delay_s``
  extra, so messages sent after it overtake it;
* partitions: some links (or all) cut for sends in ``[start_s, end_s)``.

Ids are agent numbers or names ("plant"); they are normalised with ``str``
so ``0`` and ``"0"`` are the same endpoint. Times are floats in seconds of
whatever clock the caller uses (simulated time in lock-step, monotonic wall
time in real time).

Repeatability: every link has its own random streams, seeded from
``(seed, src, dst)`` through a stable hash, and each fault has its own
stream. So a link's decisions depend only on the seed and on how many
messages that link has carried: not on how links interleave, on which
process evaluates them, nor on whether other faults are switched on.
Because of that, faults are applied where messages are received: a
receiver evaluates its incoming links (see :class:`LinkReceiver`).
"""

from __future__ import annotations

import hashlib
import heapq
import itertools
import math
import random
import threading
from array import array
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Generic, TypeVar

T = TypeVar("T")
Id = int | str
Link = tuple[str, str]

CHANNELS = ("share", "sensor", "command")
JITTER_KINDS = ("uniform", "normal")


class FaultConfigError(ValueError):
    """A fault section that cannot be used; the text names the key."""


def endpoint_id(who: Id) -> str:
    """Normalise an agent number or name to the str used for links."""
    if isinstance(who, bool) or not isinstance(who, int | str) or who == "":
        raise FaultConfigError(f"link endpoint must be an int or a name, got {who!r}")
    return str(who)


def link(src: Id, dst: Id) -> Link:
    """The normalised directed link ``src -> dst``."""
    return endpoint_id(src), endpoint_id(dst)


def link_name(lk: Link) -> str:
    """``"src->dst"``, the spelling used in JSON summaries."""
    return f"{lk[0]}->{lk[1]}"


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


@dataclass(frozen=True)
class Partition:
    """Links cut for sends in ``[start_s, end_s)``; ``links=None`` cuts all."""

    start_s: float
    end_s: float
    links: frozenset[Link] | None = None

    def cuts(self, lk: Link, t: float) -> bool:
        """Whether a message sent on ``lk`` at ``t`` is lost to this partition."""
        in_window = self.start_s <= t < self.end_s
        return in_window and (self.links is None or lk in self.links)


@dataclass(frozen=True)
class FaultConfig:
    """All fault settings of a run: defaults, per-link overrides, partitions.

    ``channels`` names the traffic the faults apply to: "share" (agent ->
    agent) by default; "sensor" (plant -> agent) and "command" (agent ->
    plant) may be added.
    """

    seed: int = 0
    default: LinkFaults = field(default_factory=LinkFaults)
    links: Mapping[Link, LinkFaults] = field(default_factory=dict)
    partitions: tuple[Partition, ...] = ()
    channels: frozenset[str] = frozenset({"share"})

    def for_link(self, src: Id, dst: Id) -> LinkFaults:
        """The faults of ``src -> dst`` (its override, else the default)."""
        return self.links.get(link(src, dst), self.default)

    def applies_to(self, channel: str) -> bool:
        """Whether faults are injected on ``channel`` ("share", "sensor", ...)."""
        return channel in self.channels

    def is_noop(self) -> bool:
        """True when no link is ever faulty (the injector can be skipped)."""
        return (
            self.default.is_perfect()
            and not self.partitions
            and all(lf.is_perfect() for lf in self.links.values())
        )


def _stream_seed(seed: int, src: str, dst: str, stream: str) -> int:
    # Python's hash() is salted per process; blake2b is stable everywhere.
    text = f"{seed}\x1f{src}\x1f{dst}\x1f{stream}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little")


class _LinkState:
    """Random streams and Gilbert-Elliott state of one directed link."""

    def __init__(self, seed: int, lk: Link, faults: LinkFaults) -> None:
        src, dst = lk
        self.faults = faults
        self.bad = False
        names = ("loss", "burst_step", "burst_loss", "dup", "delay", "reorder")
        self.rng = {n: random.Random(_stream_seed(seed, src, dst, n)) for n in names}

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


class LinkStats:
    """Counts for one directed link, and the delays observed at release."""

    def __init__(self) -> None:
        self.sent = 0  # messages seen by the injector
        self.dropped = 0  # of which lost (loss, burst or partition)
        self.partitioned = 0  # of the dropped, lost to a partition
        self.duplicated = 0  # messages delivered twice
        self.delivered = 0  # copies released to the receiver
        self.delays = array("d")

    def record_delivery(self, delay: float) -> None:
        """Count one released copy, ``delay`` = release time - send time."""
        self.delivered += 1
        self.delays.append(delay)

    def delay_summary(self) -> dict[str, float | None]:
        """Median, 99th percentile and max of the observed delays (s)."""
        if not self.delays:
            return {"median_s": None, "p99_s": None, "max_s": None}
        d = sorted(self.delays)
        return {"median_s": _quantile(d, 0.5), "p99_s": _quantile(d, 0.99), "max_s": d[-1]}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "sent": self.sent,
            "delivered": self.delivered,
            "dropped": self.dropped,
            "partitioned": self.partitioned,
            "duplicated": self.duplicated,
            **self.delay_summary(),
        }


COUNTS = ("sent", "delivered", "dropped", "partitioned", "duplicated")


def link_totals(per_link: Mapping[str, Mapping[str, Any]]) -> dict[str, int]:
    """The counts of :meth:`LinkStats.to_dict` summed over links (from any process)."""
    return {k: sum(d[k] for d in per_link.values()) for k in COUNTS}


def _quantile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated quantile of an already sorted list."""
    pos = q * (len(sorted_values) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


class FaultInjector:
    """Decides delivery times per message; one instance per process is enough.

    Thread-safe: ``on_send`` may be called from Zenoh's callback thread.
    """

    def __init__(self, config: FaultConfig | None = None) -> None:
        self.config = config or FaultConfig()
        self._links: dict[Link, _LinkState] = {}
        self._stats: dict[Link, LinkStats] = {}
        self._lock = threading.Lock()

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
        """Count one copy released on ``src -> dst`` after ``delay`` seconds."""
        with self._lock:
            self._stats_for(link(src, dst)).record_delivery(delay)

    def stats(self, src: Id, dst: Id) -> LinkStats:
        """The counters of ``src -> dst`` (created empty if unseen)."""
        with self._lock:
            return self._stats_for(link(src, dst))

    def all_stats(self) -> dict[Link, LinkStats]:
        """Counters of every link seen so far."""
        with self._lock:
            return dict(self._stats)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: per link and totals."""
        per_link = {link_name(lk): s.to_dict() for lk, s in sorted(self.all_stats().items())}
        return {"seed": self.config.seed, "links": per_link, "totals": link_totals(per_link)}

    def _state(self, lk: Link) -> _LinkState:
        state = self._links.get(lk)
        if state is None:
            state = _LinkState(self.config.seed, lk, self.config.for_link(*lk))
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


class LinkReceiver(Generic[T]):
    """The receiving end of faulty links into ``dst``.

    ``offer`` (from the receive callback) runs the injector and holds the
    copies; ``release(now)`` (from the consumer) returns the items due, in
    delivery-time order, and records their delivery and observed delay
    (release time - send time, so it includes how often the consumer polls).

    In lock-step, ``t_send`` is the message's simulated time and ``now`` the
    current tick's time: the run is then repeatable. In real time, use one
    clock for both, e.g. seconds since the run started, taken at receive
    time; partition windows are read on that same clock.
    """

    def __init__(self, injector: FaultInjector, dst: Id) -> None:
        self.injector = injector
        self.dst = endpoint_id(dst)
        self.queue: DelayQueue[T] = DelayQueue()

    def offer(self, src: Id, t_send: float, item: T) -> int:
        """Pass one message sent by ``src`` at ``t_send``; returns copies held."""
        times = self.injector.on_send(src, self.dst, t_send)
        for due in times:
            self.queue.push(due, item, t_send=t_send, src=src)
        return len(times)

    def release(self, now: float) -> list[T]:
        """Items due at ``now``, earliest delivery first."""
        held = self.queue.pop_due(now)
        for h in held:
            self.injector.record_delivery(h.src, self.dst, now - h.t_send)
        return [h.item for h in held]

    def release_with_source(self, now: float) -> list[tuple[Id, T]]:
        """Like :meth:`release` but with each item's source id (as offered)."""
        held = self.queue.pop_due(now)
        for h in held:
            self.injector.record_delivery(h.src, self.dst, now - h.t_send)
        return [(h.src, h.item) for h in held]

    def next_due(self) -> float | None:
        """When the next held item becomes due, or None."""
        return self.queue.next_due()


def describe(fc: FaultConfig) -> dict[str, Any]:
    """The injected faults as JSON: defaults, per-link overrides, partitions."""

    def lf(f: LinkFaults) -> dict[str, Any]:
        return {"loss": f.loss, "delay_s": f.delay_s, "jitter_s": f.jitter_s,
                "duplicate": f.duplicate, "reorder": f.reorder, "burst": f.burst is not None}  # fmt: skip

    return {
        "noop": fc.is_noop(),
        "seed": fc.seed,
        "channels": sorted(fc.channels),
        "default": lf(fc.default),
        "links": {link_name(k): lf(v) for k, v in sorted(fc.links.items())},
        "partitions": [
            {
                "start_s": p.start_s,
                "end_s": p.end_s,
                "links": "all" if p.links is None else sorted([list(k) for k in p.links]),
            }
            for p in fc.partitions
        ],
    }


# ---------------------------------------------------------------- parsing

_LINK_KEYS = {
    "loss": "loss",
    "delay_ms": "delay_s",
    "jitter_ms": "jitter_s",
    "jitter": "jitter",
    "duplicate": "duplicate",
    "reorder": "reorder",
    "reorder_ms": "reorder_delay_s",
    "burst": "burst",
}
_TOP_KEYS = {"seed", "links", "partitions", "channels", *_LINK_KEYS}
_BURST_KEYS = {f.name for f in fields(Burst)}
_PROB_KEYS = {"loss", "duplicate", "reorder"}
_MS_KEYS = {"delay_ms", "jitter_ms", "reorder_ms"}


def from_dict(d: Mapping[str, Any] | None, where: str = "faults") -> FaultConfig:
    """Parse the ``[faults]`` section of a scenario (a TOML dict).

    Shape::

        [faults]
        seed = 1
        loss = 0.05           # probability, [0, 1]
        delay_ms = 20         # >= 0
        jitter_ms = 5         # >= 0
        jitter = "uniform"    # or "normal"
        duplicate = 0.01
        reorder = 0.02
        reorder_ms = 50       # extra delay of a reordered message
        channels = ["share"]  # also "sensor", "command"
        [faults.burst]        # Gilbert-Elliott
        p_good_to_bad = 0.01
        p_bad_to_good = 0.3
        loss_in_good = 0.0
        loss_in_bad = 1.0
        [[faults.links]]      # per-link override of any field above
        src = 0
        dst = 1
        loss = 0.5
        [[faults.partitions]]
        links = [[0, 1], [1, 0]]   # or "all"
        start_s = 5.0
        end_s = 8.0

    Errors name the key, e.g. ``faults.loss: must be in [0, 1], got 1.5``.
    """
    if d is None:
        return FaultConfig()
    _need_table(d, where)
    _no_unknown(d, _TOP_KEYS, where)
    seed = _int(d.get("seed", 0), f"{where}.seed")
    default = _link_faults(d, LinkFaults(), where)
    links = _links(d.get("links", []), default, f"{where}.links")
    partitions = _partitions(d.get("partitions", []), f"{where}.partitions")
    channels = _channels(d.get("channels", ["share"]), f"{where}.channels")
    return FaultConfig(seed, default, links, partitions, channels)


def _link_faults(d: Mapping[str, Any], base: LinkFaults, where: str) -> LinkFaults:
    changes: dict[str, Any] = {}
    for key, attr in _LINK_KEYS.items():
        if key not in d:
            continue
        at = f"{where}.{key}"
        value = d[key]
        if key == "burst":
            changes[attr] = _burst(value, at)
        elif key == "jitter":
            if value not in JITTER_KINDS:
                raise FaultConfigError(f"{at}: must be one of {JITTER_KINDS}, got {value!r}")
            changes[attr] = value
        elif key in _PROB_KEYS:
            changes[attr] = _prob(value, at)
        else:
            changes[attr] = _non_negative(value, at) / 1000.0
    return replace(base, **changes)


def _burst(d: Any, where: str) -> Burst:
    _need_table(d, where)
    _no_unknown(d, _BURST_KEYS, where)
    for req in ("p_good_to_bad", "p_bad_to_good"):
        if req not in d:
            raise FaultConfigError(f"{where}.{req}: required")
    return Burst(**{k: _prob(v, f"{where}.{k}") for k, v in d.items()})


def _links(items: Any, default: LinkFaults, where: str) -> dict[Link, LinkFaults]:
    if not isinstance(items, list):
        raise FaultConfigError(f"{where}: must be an array of tables, got {items!r}")
    out: dict[Link, LinkFaults] = {}
    for i, item in enumerate(items):
        at = f"{where}[{i}]"
        _need_table(item, at)
        _no_unknown(item, {"src", "dst", *_LINK_KEYS}, at)
        lk = (_endpoint(item, "src", at), _endpoint(item, "dst", at))
        if lk in out:
            raise FaultConfigError(f"{at}: link {link_name(lk)} given twice")
        out[lk] = _link_faults(item, default, at)
    return out


def _partitions(items: Any, where: str) -> tuple[Partition, ...]:
    if not isinstance(items, list):
        raise FaultConfigError(f"{where}: must be an array of tables, got {items!r}")
    out = []
    for i, item in enumerate(items):
        at = f"{where}[{i}]"
        _need_table(item, at)
        _no_unknown(item, {"links", "start_s", "end_s"}, at)
        for req in ("links", "start_s", "end_s"):
            if req not in item:
                raise FaultConfigError(f"{at}.{req}: required")
        start = _number(item["start_s"], f"{at}.start_s")
        end = _number(item["end_s"], f"{at}.end_s")
        if not end > start:
            raise FaultConfigError(f"{at}.end_s: must be > start_s ({start}), got {end}")
        out.append(Partition(start, end, _partition_links(item["links"], f"{at}.links")))
    return tuple(out)


def _partition_links(value: Any, where: str) -> frozenset[Link] | None:
    if value == "all":
        return None
    if not isinstance(value, list) or not value:
        raise FaultConfigError(
            f'{where}: must be "all" or a list of [src, dst] pairs, got {value!r}'
        )
    pairs = set()
    for j, pair in enumerate(value):
        if not (isinstance(pair, list) and len(pair) == 2):
            raise FaultConfigError(f"{where}[{j}]: must be a [src, dst] pair, got {pair!r}")
        try:
            pairs.add(link(*pair))
        except FaultConfigError as exc:
            raise FaultConfigError(f"{where}[{j}]: {exc}") from None
    return frozenset(pairs)


def _channels(value: Any, where: str) -> frozenset[str]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or any(v not in CHANNELS for v in value):
        raise FaultConfigError(f"{where}: must be a list drawn from {CHANNELS}, got {value!r}")
    return frozenset(value)


def _endpoint(item: Mapping[str, Any], key: str, where: str) -> str:
    if key not in item:
        raise FaultConfigError(f"{where}.{key}: required")
    value = item[key]
    if isinstance(value, int) and not isinstance(value, bool) and value < 0:
        raise FaultConfigError(f"{where}.{key}: agent id must be >= 0, got {value}")
    try:
        return endpoint_id(value)
    except FaultConfigError as exc:
        raise FaultConfigError(f"{where}.{key}: {exc}") from None


def _need_table(d: Any, where: str) -> None:
    if not isinstance(d, Mapping):
        raise FaultConfigError(f"{where}: must be a table, got {d!r}")


def _no_unknown(d: Mapping[str, Any], known: Iterable[str], where: str) -> None:
    known = set(known)
    for key in d:
        if key not in known:
            raise FaultConfigError(f"{where}.{key}: unknown key (known: {sorted(known)})")


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FaultConfigError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise FaultConfigError(f"{where}: must be finite, got {value!r}")
    return float(value)


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FaultConfigError(f"{where}: must be an integer, got {value!r}")
    return value


def _prob(value: Any, where: str) -> float:
    p = _number(value, where)
    if not 0.0 <= p <= 1.0:
        raise FaultConfigError(f"{where}: must be in [0, 1], got {value!r}")
    return p


def _non_negative(value: Any, where: str) -> float:
    x = _number(value, where)
    if x < 0:
        raise FaultConfigError(f"{where}: must be >= 0, got {value!r}")
    return x
