"""bus.delivery: the receiving end of faulty links, in simulated time."""

from __future__ import annotations

import threading
import time

import pytest

from bus.delivery import Inbox
from bus.faults import CHANNELS, FaultConfig, FaultInjector, LinkFaults

TS = 0.005


def inbox(min_latency: float = 0.0, seed: int = 1, **faults) -> Inbox[int]:
    cfg = FaultConfig(channels={c: LinkFaults(**faults) for c in CHANNELS})
    return Inbox(FaultInjector(cfg, seed), "1", TS, min_latency)


def test_a_perfect_link_delivers_in_the_tick_it_was_sent():
    rx = inbox()
    rx.offer("0", 3, 3 * TS, "a")
    assert rx.release(3 * TS) == [("0", "a")]
    assert rx.injector.stats("0", "1").to_dict()["median_s"] == 0.0


def test_shares_take_at_least_one_tick():
    rx = inbox(min_latency=TS)
    rx.offer("0", 3, 3 * TS, "a")
    assert rx.release(3 * TS) == []
    assert rx.release(4 * TS) == [("0", "a")]


def test_a_delay_lands_on_the_tick_it_says_and_is_counted_in_simulated_time():
    rx = inbox(delay_s=0.012)  # 2.4 periods: due at the 3rd tick after sending
    rx.offer("0", 10, 10 * TS, "a")
    for k in (10, 11, 12):
        assert rx.release(k * TS) == []
    assert rx.release(13 * TS) == [("0", "a")]
    st = rx.injector.stats("0", "1").to_dict()
    assert st["delivered"] == 1 and st["median_s"] == pytest.approx(3 * TS)


def test_release_order_does_not_depend_on_arrival_order():
    a, b = inbox(), inbox()
    for src in ("2", "0", "3"):
        a.offer(src, 5, 5 * TS, src)
    for src in ("3", "2", "0"):
        b.offer(src, 5, 5 * TS, src)
    assert a.release(5 * TS) == b.release(5 * TS) == [("0", "0"), ("2", "2"), ("3", "3")]


def test_loss_and_duplicates_are_counted_and_reported():
    rx = inbox(loss=0.3, duplicate=0.1, seed=4)
    for k in range(2000):
        rx.offer("0", k, k * TS, k)
    got = rx.release(2000 * TS)
    st = rx.injector.stats("0", "1")
    assert st.sent == 2000 and len(got) == st.delivered == st.sent - st.dropped + st.duplicated
    assert st.dropped / st.sent == pytest.approx(0.3, abs=0.03)
    faults = rx.take_faults()
    assert sum(f[0] == "loss" for f in faults) == st.dropped
    assert sum(f[0] == "duplicate" for f in faults) == st.duplicated
    assert rx.take_faults() == []


def test_wait_raw_returns_when_every_source_has_sent_and_skips_the_dead():
    rx = inbox(loss=1.0)  # everything is lost, but raw arrivals still count
    alive = {"0", "2"}
    done = []

    def waiter() -> None:
        done.append(rx.wait_raw({"0", "2", "3"}, 7, timeout=10.0, alive=lambda: alive))

    t = threading.Thread(target=waiter)
    t.start()
    rx.offer("0", 7, 7 * TS, "x")
    rx.offer("2", 8, 8 * TS, "y")
    t.join(5.0)
    assert done == [set()]  # "3" is not alive: not waited for
    assert rx.wait_raw({"0"}, 9, timeout=0.01) == {"0"}


def until(pred, timeout: float = 5.0) -> None:
    """Poll ``pred`` (a waiter registering in another thread has no event to wait on)."""
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        threading.Event().wait(0.001)


def counting_notifies(rx: Inbox) -> list[int]:
    """Count the wake-ups an inbox sends its waiters."""
    calls = [0]
    notify_all = rx._cond.notify_all

    def counted() -> None:
        calls[0] += 1
        notify_all()

    rx._cond.notify_all = counted
    return calls


def test_a_waiter_is_woken_once_by_the_arrival_that_completes_its_tick():
    rx = inbox()
    calls = counting_notifies(rx)
    done = []
    t = threading.Thread(target=lambda: done.append(rx.wait_raw({"0", "1", "2"}, 4, 10.0)))
    t.start()
    until(lambda: rx._waiting)  # the waiter is inside wait_raw (it registers under the lock)
    rx.offer("0", 3, 3 * TS, "old")  # an older tick does not count
    rx.offer("0", 4, 4 * TS, "a")
    rx.offer("1", 4, 4 * TS, "b")
    assert t.is_alive() and calls[0] == 0  # two of three: nobody woken
    rx.offer("2", 5, 5 * TS, "c")  # a newer tick counts (links are FIFO)
    t.join(5)
    assert done == [set()] and calls[0] == 1


def test_wait_raw_without_time_only_says_who_is_missing():
    rx = inbox()
    rx.offer("0", 2, 2 * TS, "a")
    assert rx.wait_raw({"0", "1"}, 2, timeout=0.0) == {"1"}
    assert rx.wait_raw({"0"}, 2, timeout=0.0) == set()
    assert rx._awaited == []  # nothing left registered


def test_two_waiters_on_one_inbox_are_both_released():
    rx = inbox()
    out: dict[str, set[str]] = {}

    def wait(name: str, sources: set[str]) -> None:
        out[name] = rx.wait_raw(sources, 1, timeout=10.0)

    threads = [threading.Thread(target=wait, args=("a", {"0"})),
               threading.Thread(target=wait, args=("b", {"0", "1"}))]  # fmt: skip
    for t in threads:
        t.start()
    until(lambda: rx._waiting == 2)
    rx.offer("0", 1, TS, "x")
    threads[0].join(5)
    assert out == {"a": set()} and threads[1].is_alive()
    rx.offer("1", 1, TS, "y")
    threads[1].join(5)
    assert out == {"a": set(), "b": set()} and rx._awaited == []


def test_a_wake_makes_the_waiter_ask_again_who_is_alive():
    rx = inbox()
    alive = {"0", "1"}
    done = []
    t = threading.Thread(target=lambda: done.append(rx.wait_raw({"0", "1"}, 1, 10.0,
                                                                lambda: set(alive))))  # fmt: skip
    t.start()
    until(lambda: rx._waiting)
    rx.offer("0", 1, TS, "x")
    alive.discard("1")  # "1" died: the liveliness watcher wakes the inbox
    rx.wake()
    t.join(5)
    assert done == [set()]


def test_perfect_links_with_a_latency_keep_later_shares_for_their_tick():
    """Shares of two ticks on perfect links (the in-process runner offers a tick's shares
    before every receiver has released the previous tick's): each tick gets its own, in the
    fixed order, whatever the arrival order."""
    rx = inbox(min_latency=TS)
    for src in ("10", "2", "7"):
        rx.offer(src, 4, 4 * TS, f"{src}@4")
    rx.offer("3", 5, 5 * TS, "3@5")  # due at tick 6
    rx.offer("1", 5, 5 * TS, "1@5")
    assert rx.release(4 * TS) == []
    assert rx.release(5 * TS) == [("10", "10@4"), ("2", "2@4"), ("7", "7@4")]  # str order
    assert rx.pending() == 2
    assert rx.release(6 * TS) == [("1", "1@5"), ("3", "3@5")]
    assert rx.release(7 * TS) == [] and rx.pending() == 0


def test_perfect_and_faulty_links_into_one_inbox_release_in_the_one_order():
    """A faulty link next to perfect ones (per-link faults): the perfect links' shares and
    the faulty one's go out together in the order (tick, send time, sender, send order)."""
    faulty = LinkFaults(delay_s=0.002)  # under the one-tick minimum latency: no effect on it
    cfg = FaultConfig(links={("5", "1"): faulty}, channels={})
    rx = Inbox(FaultInjector(cfg, 0), "1", TS, TS)
    for src in ("9", "5", "0"):
        rx.offer(src, 8, 8 * TS, src)
    assert rx.release(9 * TS) == [("0", "0"), ("5", "5"), ("9", "9")]


@pytest.mark.parametrize("faults", [{}, {"loss": 0.3, "delay_s": 0.006}])
def test_offer_release_is_offer_then_release(faults):
    """The in-process hand-over (one call) leaves the counts, delays and results of the
    two calls, on a perfect link (its short path) and a faulty one alike."""
    one, two = inbox(seed=3, **faults), inbox(seed=3, **faults)
    got_one, got_two = [], []
    for k in range(300):
        got_one += one.offer_release("plant", k, k * TS, k, k * TS)
        two.offer("plant", k, k * TS, k)
        got_two += two.release(k * TS)
    assert got_one == got_two and len(got_one) > 150
    assert one.raw_tick("plant") == two.raw_tick("plant") == 299
    a, b = one.injector.stats("plant", "1"), two.injector.stats("plant", "1")
    assert a.to_dict() == b.to_dict() and list(a.delays) == list(b.delays)
