"""Receiving helpers that never block the caller and never crash on garbage.

:class:`Subscription` wraps a Zenoh subscriber. Its callback runs on a thread
of its own (zenoh-python's default), or with ``direct=True`` on Zenoh's
network thread itself, one thread hand-over less per message (what the
lock-step tick loop uses); either way it only decodes (a few microseconds
for these fixed layouts) and hands the message to a sink that must not
block for long. A payload that fails :func:`bus.messages.decode`,
that arrives on the wrong channel, or whose id disagrees with the sender
named in the key, is counted, logged on one line naming key and sender,
and dropped.

With ``bounds`` (the run's team size and length) a decoded message is also
checked by :func:`bus.messages.validate` (ids in range, ticks within the run,
relay rows naming real robots) before any sink sees it. Rejections are
counted per key and sender (:meth:`Subscription.snapshot`).

:class:`Fifo` keeps an in-order stream the consumer can wait on with a timeout.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Self, TypeVar

import zenoh

from bus import keys
from bus.messages import (
    Control,
    Message,
    MessageError,
    NeighbourShare,
    RunBounds,
    SensorReading,
    WheelCommand,
    decode,
    validate,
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
# Parsed keys kept per subscription: a run has a few dozen keys; parsing one costs
# more than decoding its message.
_KEY_CACHE = 1024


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
    by_sender: dict[str, int] = field(default_factory=dict)  # rejections per "key from sender"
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
            "rejected_by_key": dict(self.by_sender),
        }


class Subscription:
    """A subscriber that decodes, checks and hands good messages to ``sink``.

    ``sink(sender, message)`` runs on the subscriber's thread (with
    ``direct=True``, Zenoh's network thread: the sink must then return in
    microseconds and never wait for another message). ``decoder`` defaults
    to :func:`bus.messages.decode`; ``check`` to :func:`check_message` (pass
    ``None`` to skip, e.g. for raw telemetry). Keys outside the ``bus.keys``
    namespace are rejected. Counters are in ``stats``; :meth:`snapshot`
    copies them consistently.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        sink: Sink,
        *,
        decoder: Decoder = decode,
        check: Callable[[keys.KeyInfo, Any], None] | None = check_message,
        bounds: RunBounds | None = None,
        name: str | None = None,
        direct: bool = False,
    ) -> None:
        self.key_expr = key_expr
        self._bounds = bounds
        self.name = name or key_expr
        self.stats = ReceiveStats()
        self._sink = sink
        self._decode = decoder
        self._check = check
        self._lock = threading.Lock()
        self._log_count: dict[str, int] = {}
        self._keys: dict[str, keys.KeyInfo] = {}
        handler = zenoh.handlers.Callback(self._on_sample, indirect=not direct)
        self._sub = session.declare_subscriber(key_expr, handler)

    def _key_info(self, key: str) -> keys.KeyInfo:
        info = self._keys.get(key)
        if info is None:
            info = keys.parse(key)  # raises on a foreign key: never cached
            if len(self._keys) < _KEY_CACHE:
                self._keys[key] = info
        return info

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self._count("ignored")
            return
        sender: keys.Id | str = "?"
        try:
            info = self._key_info(key)
            sender = info.sender
            msg = self._decode(sample.payload.to_bytes())
            if self._check is not None:
                self._check(info, msg)
            if self._bounds is not None:
                validate(msg, self._bounds)
        except (MessageError, MismatchError, keys.BusKeyError) as exc:
            self._reject(key, sender, exc)
            return
        except Exception as exc:  # a custom decoder's bug must not kill Zenoh's thread either
            self._reject(key, sender, exc)
            return
        with self._lock:
            self.stats.received += 1
            self.stats.accepted += 1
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
            who = key if len(self.stats.by_sender) < 1000 else "(other keys)"
            self.stats.by_sender[who] = self.stats.by_sender.get(who, 0) + 1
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
