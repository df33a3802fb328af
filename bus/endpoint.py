"""Receiving helpers that never block the caller and never crash on garbage.

:class:`Subscription` wraps a Zenoh subscriber. Its callback runs on Zenoh's
receive thread, which every subscriber of the session shares, so it only
decodes (a few microseconds for these fixed layouts) and hands the message
to a sink that enqueues. A payload that fails :func:`bus.messages.decode`,
that arrives on the wrong channel, or whose id disagrees with the sender
named in the key, is counted, logged on one line naming key and sender,
and dropped.

Sinks: :class:`Latest` keeps the newest message per sender, read as
``(message, age)`` without blocking; :class:`Fifo` keeps an in-order stream
the consumer can wait on with a timeout.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Generic, Self, TypeVar

import zenoh

from bus import keys
from bus.faults import LinkReceiver
from bus.messages import (
    Control,
    Message,
    MessageError,
    NeighbourShare,
    SensorReading,
    WheelCommand,
    decode,
)

log = logging.getLogger("bus.endpoint")

T = TypeVar("T")
Sink = Callable[[keys.Id, Any], None]
Decoder = Callable[[bytes], Any]
Clock = Callable[[], float]

_EXPECTED: dict[keys.Channel, type] = {
    keys.Channel.SENSOR: SensorReading,
    keys.Channel.COMMAND: WheelCommand,
    keys.Channel.SHARE: NeighbourShare,
    keys.Channel.CONTROL: Control,
}

# Log the first few rejects per key, then one in this many, so a flood of
# garbage cannot flood the log too.
_LOG_FIRST = 5
_LOG_EVERY = 1000


class MismatchError(ValueError):
    """A decoded message that does not belong where it arrived."""


def check_message(info: keys.KeyInfo, msg: Message) -> None:
    """Raise :class:`MismatchError` if ``msg`` does not fit the key it came on."""
    expected = _EXPECTED.get(info.channel)
    if expected is not None and not isinstance(msg, expected):
        raise MismatchError(f"{type(msg).__name__} on {info.channel.value} channel")
    if isinstance(msg, Control):
        try:
            want = keys.control_sender_id(info.sender)
        except keys.BusKeyError:
            return  # a named sender without a number (e.g. "recorder") may say anything
        if msg.sender != want:
            raise MismatchError(f"control sender {msg.sender} but key names {info.sender!r}")
        return
    agent = getattr(msg, "agent_id", None)
    if agent is not None and agent != info.sender:
        raise MismatchError(f"agent_id {agent} but key names sender {info.sender!r}")


@dataclass
class ReceiveStats:
    """What a subscription has seen."""

    received: int = 0
    accepted: int = 0
    rejected: int = 0
    ignored: int = 0  # DELETE samples and the like
    reasons: dict[str, int] = field(default_factory=dict)
    sink_errors: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy."""
        return {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "ignored": self.ignored,
            "sink_errors": self.sink_errors,
            "reasons": dict(self.reasons),
        }


class Subscription:
    """A subscriber that decodes, checks and hands good messages to ``sink``.

    ``sink(sender, message)`` runs on Zenoh's thread: it must only enqueue.
    ``decoder`` defaults to :func:`bus.messages.decode`; ``check`` to
    :func:`check_message` (pass ``None`` to skip, e.g. for raw telemetry).
    Keys outside the ``bus.keys`` namespace are rejected. Counters are in
    ``stats``; :meth:`snapshot` copies them consistently.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        sink: Sink,
        *,
        decoder: Decoder = decode,
        check: Callable[[keys.KeyInfo, Any], None] | None = check_message,
        name: str | None = None,
    ) -> None:
        self.key_expr = key_expr
        self.name = name or key_expr
        self.stats = ReceiveStats()
        self._sink = sink
        self._decode = decoder
        self._check = check
        self._lock = threading.Lock()
        self._log_count: dict[str, int] = {}
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self._count("ignored")
            return
        sender: keys.Id | str = "?"
        try:
            info = keys.parse(key)
            sender = info.sender
            msg = self._decode(sample.payload.to_bytes())
            if self._check is not None:
                self._check(info, msg)
        except (MessageError, MismatchError, keys.BusKeyError) as exc:
            self._reject(key, sender, exc)
            return
        except Exception as exc:  # a custom decoder's bug must not kill Zenoh's thread either
            self._reject(key, sender, exc)
            return
        self._count("accepted")
        try:
            self._sink(info.sender, msg)
        except Exception:  # a broken sink must not kill Zenoh's thread
            self._count("sink_errors")
            log.exception("%s: sink failed for key %s", self.name, key)

    def _count(self, what: str) -> None:
        with self._lock:
            if what != "sink_errors":  # a sink error follows an accepted message
                self.stats.received += 1
            setattr(self.stats, what, getattr(self.stats, what) + 1)

    def _reject(self, key: str, sender: object, exc: Exception) -> None:
        reason = type(exc).__name__
        with self._lock:
            self.stats.received += 1
            self.stats.rejected += 1
            self.stats.reasons[reason] = self.stats.reasons.get(reason, 0) + 1
            n = self._log_count[key] = self._log_count.get(key, 0) + 1
        if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
            log.warning(
                "%s: dropped message #%d on key %s from sender %s: %s",
                self.name,
                n,
                key,
                sender,
                exc,
            )

    def snapshot(self) -> dict[str, Any]:
        """A consistent JSON-ready copy of the counters."""
        with self._lock:
            return self.stats.to_dict()

    def close(self) -> None:
        """Undeclare the subscriber (idempotent; closing the session also does it)."""
        with contextlib.suppress(zenoh.ZError):  # session already closed
            self._sub.undeclare()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class Latest(Generic[T]):
    """The newest message per sender, with its age; reads never block.

    With ``by_tick`` (default), a message whose ``tick`` is older than the one
    held is ignored (counted in ``stale``), so a late or reordered arrival
    never replaces fresher data.
    """

    def __init__(self, *, by_tick: bool = True, clock: Clock = time.monotonic) -> None:
        self._by_tick = by_tick
        self._clock = clock
        self._items: dict[keys.Id, tuple[T, float]] = {}
        self._lock = threading.Lock()
        self.stale = 0

    def put(self, sender: keys.Id, msg: T) -> None:
        """Store ``msg`` as the newest from ``sender`` (a :data:`Sink`)."""
        now = self._clock()
        with self._lock:
            old = self._items.get(sender)
            if old is not None and self._by_tick and _tick(msg) < _tick(old[0]):
                self.stale += 1
                return
            self._items[sender] = (msg, now)

    __call__ = put

    def get(self, sender: keys.Id) -> tuple[T, float] | None:
        """``(message, age in seconds)`` of ``sender``'s newest, or None."""
        now = self._clock()
        with self._lock:
            item = self._items.get(sender)
        return None if item is None else (item[0], now - item[1])

    def snapshot(self, senders: Iterable[keys.Id] | None = None) -> dict[keys.Id, tuple[T, float]]:
        """``{sender: (message, age)}`` for ``senders`` (all if None) that have one."""
        now = self._clock()
        with self._lock:
            items = dict(self._items)
        wanted = items if senders is None else senders
        return {s: (items[s][0], now - items[s][1]) for s in wanted if s in items}

    def senders(self) -> set[keys.Id]:
        """Every sender heard from."""
        with self._lock:
            return set(self._items)


def _tick(msg: object) -> float:
    tick = getattr(msg, "tick", None)
    return float("-inf") if tick is None else tick


class Fifo(Generic[T]):
    """A thread-safe FIFO whose producer never blocks.

    ``maxlen=None`` (default) is unbounded, right for lock-step streams that
    must not lose anything; with ``maxlen`` the oldest item is dropped on
    overflow and counted in ``overflow``.
    """

    def __init__(self, maxlen: int | None = None) -> None:
        self._items: deque[T] = deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._closed = False
        self.overflow = 0

    def put(self, item: T) -> None:
        """Append ``item`` and wake one waiter."""
        with self._cond:
            if self._maxlen is not None and len(self._items) >= self._maxlen:
                self._items.popleft()
                self.overflow += 1
            self._items.append(item)
            self._cond.notify()

    def sink(self, _sender: keys.Id, msg: T) -> None:
        """A :data:`Sink` that enqueues the message (sender is in the message)."""
        self.put(msg)

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, waiting up to ``timeout`` s; None on timeout or close."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                return None
            return self._items.popleft() if self._items else None

    def get_nowait(self) -> T | None:
        """The oldest item, or None if empty."""
        with self._cond:
            return self._items.popleft() if self._items else None

    def wait_for(self, pred: Callable[[T], bool], timeout: float | None = None) -> T | None:
        """Wait for and remove the first item satisfying ``pred``; others stay queued."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                for i, item in enumerate(self._items):
                    if pred(item):
                        del self._items[i]
                        return item
                left = None if deadline is None else deadline - time.monotonic()
                if self._closed or (left is not None and left <= 0):
                    return None
                self._cond.wait(left)

    def drain(self) -> list[T]:
        """Remove and return everything queued."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        """Wake every waiter; later ``get`` calls return what is left, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


def delayed_sink(
    receiver: LinkReceiver[Any], t_send: Callable[[Any], float] = lambda msg: msg.t
) -> Sink:
    """A :data:`Sink` that passes messages through a fault-injecting receiver.

    ``t_send`` gives the send time on the receiver's fault clock: the message's
    own ``t`` (simulated time) in lock-step; in real time pass something like
    ``lambda _msg: time.monotonic() - run_start`` (the receive time, as the
    sender's clock is not ours). The consumer then moves what is due::

        for sender, msg in receiver.release_with_source(now):
            latest.put(sender, msg)
    """

    def sink(sender: keys.Id, msg: Any) -> None:
        receiver.offer(sender, t_send(msg), msg)

    return sink


def subscribe_latest(
    session: zenoh.Session, key_expr: str, **kw: Any
) -> tuple[Subscription, Latest[Any]]:
    """A subscription feeding a new :class:`Latest` store."""
    store: Latest[Any] = Latest()
    return Subscription(session, key_expr, store.put, **kw), store


def subscribe_fifo(
    session: zenoh.Session, key_expr: str, maxlen: int | None = None, **kw: Any
) -> tuple[Subscription, Fifo[Any]]:
    """A subscription feeding a new :class:`Fifo`."""
    fifo: Fifo[Any] = Fifo(maxlen)
    return Subscription(session, key_expr, fifo.sink, **kw), fifo
