"""bus.endpoint stores and checks; at the end, its Zenoh path with real sessions on 127.0.0.1
(direct delivery, the key cache) and the liveliness snapshot (more in test_bus_zenoh)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bus import keys
from bus.endpoint import Fifo, MismatchError, Subscription, check_message
from bus.liveliness import AliveWatcher, declare_alive
from bus.messages import (
    Control,
    ControlKind,
    MessageError,
    NeighbourShare,
    RunBounds,
    SensorReading,
    WheelCommand,
    encode,
    validate,
)
from bus.session import open_session, publisher, wait_matched
from bus.topology import hub_config, loopback_endpoint, member_config


def share(agent: int, tick: int) -> NeighbourShare:
    return NeighbourShare(tick, tick * 0.1, agent, (0.0, 0.0), (0.0, 0.0), False, 0, False)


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
    check_message(info(keys.command("r", 2)), WheelCommand(0, 0.0, 2, (0.0, 0.0)))
    check_message(info(keys.control("r", "plant")), Control(ControlKind.START, -1, 0))
    check_message(info(keys.control("r", 4)), Control(ControlKind.READY, 4, 0))
    check_message(info(keys.control("r", "recorder")), Control(ControlKind.READY, -3, 0))


@pytest.mark.parametrize(
    ("key", "msg"),
    [
        (keys.share("r", 3), share(4, 0)),
        (keys.command("r", 3), share(3, 0)),
        (keys.control("r", "plant"), Control(ControlKind.START, -2, 0)),
        (keys.control("r", 1), Control(ControlKind.READY, 2, 0)),
        (keys.control("r", "recorder"), Control(ControlKind.STOP, -2, 0)),
    ],
)
def test_check_message_rejects_mismatches(key: str, msg) -> None:
    with pytest.raises(MismatchError):
        check_message(info(key), msg)


BOUNDS = RunBounds(n_agents=3, ticks=1000)


@pytest.mark.parametrize(
    ("msg", "why"),
    [
        (share(99, 0), "agent id 99"),
        (share(1, 5000), "tick 5000"),
        (share(1, 0)._replace(known=np.array([[99.0, 0, 0, 0, 0, 0, 0]])), "relay row naming"),
        (share(1, 0)._replace(known=np.array([[0.5, 0, 0, 0, 0, 0, 0]])), "relay row naming"),
        (share(1, 0)._replace(known=np.array([[0.0] * 7, [-1.0] + [0.0] * 6])), "relay row naming"),
        (share(1, 0)._replace(known=np.array([[3.0, 0, 0, 0, 0, 0, 0]])), "relay row naming"),
        (share(1, 0)._replace(known=np.zeros((9, 7))), "9 relay rows"),
        (share(1, 0)._replace(formation=-1), "formation index"),
        (WheelCommand(0, 0.0, -1, (0.0, 0.0)), "agent id -1"),
        (SensorReading(0, 0.0, 1, False, (0.0,) * 8, roster=((7, 0),)), "roster row"),
        (
            SensorReading(0, 0.0, 1, False, (0.0,) * 8, np.array([[99.0, 0, 0, 0, 1]])),
            "unknown kind",
        ),
    ],
)
def test_hostile_but_well_formed_messages_are_refused(msg, why) -> None:
    with pytest.raises(MessageError, match=why):
        validate(msg, BOUNDS)


def test_valid_messages_pass_the_run_bounds() -> None:
    validate(share(2, 1000)._replace(known=np.array([[0.0, 0, 0, 0, 0, 0, 0]])), BOUNDS)
    validate(SensorReading(5, 0.025, 0, False, (0.0,) * 8, roster=((0, 0), (2, 4))), BOUNDS)


# -- real sessions on 127.0.0.1 -----------------------------------------------------------
WAIT = 10.0  # generous: the 2-core machine may be busy


@pytest.fixture
def pair():
    """Two peer sessions in this process, the second joined through the first."""
    endpoint = loopback_endpoint()
    with open_session(hub_config(endpoint)) as a, open_session(member_config(endpoint)) as b:
        yield a, b


@pytest.mark.parametrize("direct", [False, True])
def test_a_subscription_delivers_in_order_on_the_thread_it_was_asked_for(pair, direct) -> None:
    plant, agent = pair
    run = keys.new_run_id()
    got: list[WheelCommand] = []
    threads: set[bool] = set()
    done = threading.Event()

    def sink(_sender, msg) -> None:
        # Zenoh's own threads are not Python's: they show as dummy threads.
        threads.add(isinstance(threading.current_thread(), threading._DummyThread))
        got.append(msg)
        if len(got) == 50:
            done.set()

    sub = Subscription(plant, keys.any_command(run), sink, bounds=BOUNDS, direct=direct)
    pub = publisher(agent, keys.command(run, 1))
    assert wait_matched(pub, WAIT)
    sent = [WheelCommand(k, k * 0.005, 1, (0.1 * k, -1e-300)) for k in range(50)]
    for msg in sent:
        pub.put(encode(msg))
    assert done.wait(WAIT)
    assert got == sent and threads == {direct}
    assert sub.snapshot()["accepted"] == 50 and sub.snapshot()["received"] == 50
    sub.close()


def test_foreign_keys_are_refused_every_time_and_never_cached(pair) -> None:
    plant, agent = pair
    run = keys.new_run_id()
    fifo: Fifo = Fifo()
    sub = Subscription(plant, f"{keys.ROOT}/{run}/command/**", fifo.sink, direct=True)
    good, bad = keys.command(run, 2), f"{keys.ROOT}/{run}/command/2/extra"
    pub_bad, pub_good = publisher(agent, bad), publisher(agent, good)
    assert wait_matched(pub_bad, WAIT) and wait_matched(pub_good, WAIT)
    for _ in range(3):
        pub_bad.put(encode(WheelCommand(0, 0.0, 2, (0.0, 0.0))))
    pub_good.put(encode(WheelCommand(0, 0.0, 2, (0.0, 0.0))))
    assert fifo.get(WAIT) == WheelCommand(0, 0.0, 2, (0.0, 0.0))
    stats = sub.snapshot()
    assert stats["rejected"] == 3 and stats["accepted"] == 1
    assert list(sub._keys) == [good]
    sub.close()


def test_the_liveliness_snapshot_is_one_object_until_someone_joins_or_leaves(pair) -> None:
    plant, agent = pair
    run = keys.new_run_id()
    watcher = AliveWatcher(plant, run)
    before = watcher.snapshot()
    assert watcher.snapshot() is before and before == frozenset()
    token = declare_alive(agent, run, keys.agent_role(3))
    assert watcher.wait_alive([keys.agent_role(3)], WAIT)
    joined = watcher.snapshot()
    assert joined == {"agent/3"} and joined is not before and watcher.snapshot() is joined
    token.undeclare()
    assert watcher.wait_gone([keys.agent_role(3)], WAIT)
    assert watcher.snapshot() == frozenset() and watcher.snapshot() is not joined
    watcher.close()
