"""Who is alive: liveliness tokens per role, and a watcher of joins/leaves.

A token lives as long as its session: it disappears when the process closes
the session, exits or is killed (the TCP link closes at once), or, for a
frozen process (SIGSTOP, stuck debugger), when the link lease expires
(``BusConfig.lease_ms``; about one lease).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Self

import zenoh

from bus import keys

Clock = Callable[[], float]
Token = zenoh.LivelinessToken  # what declare_alive returns; undeclare() withdraws it


@dataclass(frozen=True, slots=True)
class AliveEvent:
    """``role`` joined (``joined=True``) or left at ``t`` (watcher's clock)."""

    role: str
    joined: bool
    t: float


def declare_alive(session: zenoh.Session, run: str, role: str) -> Token:
    """Declare that ``role`` is alive in ``run`` for as long as ``session`` is."""
    return session.liveliness().declare_token(keys.alive(run, role))


class AliveWatcher:
    """Tracks which roles of a run are alive, with join/leave timestamps.

    Subscribes with history, so roles alive before the watcher started are
    reported as joins too. ``on_event`` (optional) runs on Zenoh's thread:
    keep it short.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        *,
        clock: Clock = time.monotonic,
        on_event: Callable[[AliveEvent], None] | None = None,
    ) -> None:
        self.run = run
        self._clock = clock
        self._on_event = on_event
        self._alive: set[str] = set()
        self._left: dict[str, float] = {}  # role -> when it left, while it stays away
        self._snapshot: frozenset[str] = frozenset()
        self._events: list[AliveEvent] = []
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            keys.any_alive(run), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            role = str(keys.parse(str(sample.key_expr)).sender)
        except keys.BusKeyError:
            return  # not one of ours
        joined = sample.kind == zenoh.SampleKind.PUT
        event = AliveEvent(role, joined, self._clock())
        with self._cond:
            if joined:
                self._alive.add(role)
                self._left.pop(role, None)
            else:
                self._alive.discard(role)
                self._left[role] = event.t
            self._snapshot = frozenset(self._alive)
            self._events.append(event)
            self._cond.notify_all()
        if self._on_event is not None:
            self._on_event(event)

    def alive(self) -> set[str]:
        """Roles alive now."""
        with self._cond:
            return set(self._alive)

    def snapshot(self) -> frozenset[str]:
        """Roles alive now, without a copy: the same object until someone joins or leaves,
        so a caller asking every tick can keep what it derived from it (``is`` check)."""
        return self._snapshot

    def gone_for(self, role: str) -> float:
        """How long ``role`` has been missing from the bus: 0 if it is alive or was never
        seen leave. A process starved past its link lease drops out and comes back, so a
        caller counts it gone only after a grace (formation.nodes.LAUNCHER_GRACE_S). One
        dict look-up: cheap enough to ask every tick."""
        left = self._left.get(role)
        return 0.0 if left is None else self._clock() - left

    def events(self) -> list[AliveEvent]:
        """Every join and leave seen so far, in arrival order."""
        with self._cond:
            return list(self._events)

    def wait_alive(self, roles: Iterable[str], timeout: float) -> bool:
        """Wait until every role in ``roles`` is alive; False on timeout."""
        want = set(roles)
        with self._cond:
            return self._cond.wait_for(lambda: want <= self._alive, timeout)

    def wait_gone(self, roles: Iterable[str], timeout: float) -> bool:
        """Wait until no role in ``roles`` is alive; False on timeout."""
        want = set(roles)
        with self._cond:
            return self._cond.wait_for(lambda: not (want & self._alive), timeout)

    def last_event(self, role: str, joined: bool) -> AliveEvent | None:
        """The latest join (or leave) of ``role``, if any."""
        with self._cond:
            for ev in reversed(self._events):
                if ev.role == role and ev.joined == joined:
                    return ev
        return None

    def close(self) -> None:
        """Stop watching."""
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
