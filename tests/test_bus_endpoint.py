"""bus.endpoint stores and checks (no network; the Zenoh path is in test_bus_zenoh)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bus import keys
from bus.endpoint import Fifo, Latest, MismatchError, check_message
from bus.messages import Control, ControlKind, NeighbourShare, WheelCommand


def share(agent: int, tick: int) -> NeighbourShare:
    return NeighbourShare(tick, tick * 0.1, agent, np.zeros(2), np.zeros(2), False, 0, False)


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_latest_returns_message_and_age_without_blocking() -> None:
    clock = FakeClock()
    store: Latest[NeighbourShare] = Latest(clock=clock)
    assert store.get(1) is None
    store.put(1, share(1, 5))
    clock.now += 0.25
    msg, age = store.get(1)
    assert msg.tick == 5 and age == pytest.approx(0.25)
    store.put(2, share(2, 1))
    assert set(store.snapshot()) == {1, 2} and set(store.snapshot([2, 3])) == {2}
    assert store.senders() == {1, 2}


def test_latest_ignores_older_ticks() -> None:
    store: Latest[NeighbourShare] = Latest()
    store.put(1, share(1, 5))
    store.put(1, share(1, 4))  # a late arrival must not replace fresher data
    assert store.get(1)[0].tick == 5 and store.stale == 1
    store.put(1, share(1, 6))
    assert store.get(1)[0].tick == 6


def test_fifo_keeps_order_and_get_times_out() -> None:
    fifo: Fifo[int] = Fifo()
    for i in range(5):
        fifo.put(i)
    assert [fifo.get(0) for _ in range(5)] == list(range(5))
    assert fifo.get(timeout=0.01) is None
    assert fifo.get_nowait() is None


def test_fifo_wakes_a_waiting_consumer() -> None:
    fifo: Fifo[str] = Fifo()
    got: list[str | None] = []
    started = threading.Event()

    def consume() -> None:
        started.set()
        got.append(fifo.get(timeout=10))

    t = threading.Thread(target=consume)
    t.start()
    started.wait(5)
    fifo.put("hello")
    t.join(5)
    assert got == ["hello"]


def test_fifo_close_wakes_waiters_and_wait_for_selects() -> None:
    fifo: Fifo[int] = Fifo()
    for i in (1, 2, 3):
        fifo.put(i)
    assert fifo.wait_for(lambda x: x == 2, timeout=0) == 2
    assert fifo.drain() == [1, 3]
    result: list[int | None] = []
    t = threading.Thread(target=lambda: result.append(fifo.wait_for(lambda x: x > 9, 10)))
    t.start()
    fifo.put(4)
    fifo.close()
    t.join(5)
    assert result == [None] and fifo.get(10) == 4 and fifo.get(10) is None


def test_bounded_fifo_drops_oldest_and_counts() -> None:
    fifo: Fifo[int] = Fifo(maxlen=3)
    for i in range(5):
        fifo.put(i)
    assert fifo.drain() == [2, 3, 4] and fifo.overflow == 2


def info(key: str) -> keys.KeyInfo:
    return keys.parse(key)


def test_check_message_accepts_matching_sender_and_channel() -> None:
    check_message(info(keys.share("r", 3)), share(3, 0))
    check_message(info(keys.command("r", 2)), WheelCommand(0, 0.0, 2, np.zeros(2)))
    check_message(info(keys.control("r", "plant")), Control(ControlKind.START, -1, 0))
    check_message(info(keys.control("r", 4)), Control(ControlKind.READY, 4, 0))
    check_message(info(keys.control("r", "recorder")), Control(ControlKind.READY, 9, 0))


@pytest.mark.parametrize(
    ("key", "msg"),
    [
        (keys.share("r", 3), share(4, 0)),
        (keys.command("r", 3), share(3, 0)),
        (keys.control("r", "plant"), Control(ControlKind.START, -2, 0)),
        (keys.control("r", 1), Control(ControlKind.READY, 2, 0)),
    ],
)
def test_check_message_rejects_mismatches(key: str, msg) -> None:
    with pytest.raises(MismatchError):
        check_message(info(key), msg)
