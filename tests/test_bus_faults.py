"""bus.faults: statistics, determinism, channels, delay queue."""

from __future__ import annotations

import itertools
import statistics

import pytest

from bus.faults import (
    CHANNELS,
    Burst,
    DelayQueue,
    FaultConfig,
    FaultInjector,
    LinkFaults,
    Partition,
    channel_of,
    link,
)


def injector(seed: int = 1, **faults) -> FaultInjector:
    """Every channel with the same faults."""
    cfg = FaultConfig(channels={c: LinkFaults(**faults) for c in CHANNELS})
    return FaultInjector(cfg, seed)


def decisions(inj: FaultInjector, src, dst, n: int, dt: float = 0.001) -> list[list[float]]:
    return [inj.on_send(src, dst, i * dt) for i in range(n)]


def test_perfect_link_delivers_once_at_send_time() -> None:
    inj = injector()
    assert inj.config.is_noop()
    assert decisions(inj, 0, 1, 5) == [[i * 0.001] for i in range(5)]


def test_independent_loss_rate() -> None:
    out = decisions(injector(loss=0.3), 0, 1, 20000)
    lost = sum(not d for d in out) / len(out)
    assert abs(lost - 0.3) < 0.02


def test_loss_is_counted_in_stats() -> None:
    inj = injector(loss=0.3)
    out = decisions(inj, 0, 1, 1000)
    s = inj.stats(0, 1)
    assert s.sent == 1000 and s.dropped == sum(not d for d in out)


def test_uniform_jitter_bounds_and_moments() -> None:
    inj = injector(delay_s=0.020, jitter_s=0.005)
    delays = [d[0] - i * 0.001 for i, d in enumerate(decisions(inj, 0, 1, 20000))]
    assert min(delays) >= 0.015 - 1e-12 and max(delays) <= 0.025 + 1e-12
    assert abs(statistics.fmean(delays) - 0.020) < 0.0002
    assert abs(statistics.pstdev(delays) - 0.005 / 3**0.5) < 0.0002


def test_normal_jitter_moments() -> None:
    inj = injector(delay_s=0.050, jitter_s=0.005, jitter="normal")
    delays = [d[0] - i * 0.001 for i, d in enumerate(decisions(inj, 0, 1, 20000))]
    assert abs(statistics.fmean(delays) - 0.050) < 0.0002
    assert abs(statistics.pstdev(delays) - 0.005) < 0.0002


@pytest.mark.parametrize("kind", ["uniform", "normal"])
def test_total_delay_is_never_negative(kind: str) -> None:
    inj = injector(delay_s=0.001, jitter_s=0.010, jitter=kind)
    for i, d in enumerate(decisions(inj, 0, 1, 5000)):
        assert d[0] >= i * 0.001


def test_duplication_rate_and_stats() -> None:
    inj = injector(duplicate=0.1, delay_s=0.01, jitter_s=0.005)
    out = decisions(inj, 0, 1, 20000)
    dup = sum(len(d) == 2 for d in out)
    assert abs(dup / 20000 - 0.1) < 0.01
    assert all(len(d) in (1, 2) for d in out)
    assert inj.stats(0, 1).duplicated == dup
    assert all(d == sorted(d) for d in out)


def release_order(inj: FaultInjector, n: int, dt: float = 0.001) -> list[int]:
    from bus.delivery import Inbox

    rx: Inbox[int] = Inbox(inj, "1", dt)
    order: list[int] = []
    for i in range(n):
        rx.offer("0", i, i * dt, i)
        order += [item for _, item in rx.release(i * dt)]
    order += [item for _, item in rx.release(1e6)]
    return order


def test_without_reorder_fixed_delay_keeps_order() -> None:
    order = release_order(injector(delay_s=0.003), 2000)
    assert order == list(range(2000))


def test_reorder_makes_later_messages_overtake() -> None:
    inj = injector(reorder=0.1, reorder_delay_s=0.005)
    order = release_order(inj, 5000)
    assert sorted(order) == list(range(5000))
    late = sum(1 for a, b in itertools.pairwise(order) if a > b)
    assert late > 300  # ~10% of messages are held back and overtaken
    overtaken = sum(
        len(d) == 1 and d[0] - i * 0.001 > 0.004
        for i, d in enumerate(decisions(injector(reorder=0.1, reorder_delay_s=0.005), 0, 1, 20000))
    )
    assert abs(overtaken / 20000 - 0.1) < 0.01


def test_partition_drops_exactly_in_window() -> None:
    cfg = FaultConfig(partitions=(Partition(1.0, 2.0, frozenset({link(0, 1)})),))
    inj = FaultInjector(cfg)
    times = [i * 0.01 for i in range(300)]
    for t in times:
        got = inj.on_send(0, 1, t)
        assert (got == []) == (1.0 <= t < 2.0), t
        assert inj.on_send(1, 0, t) == [t]  # the reverse link is not cut
    assert inj.stats(0, 1).partitioned == sum(1.0 <= t < 2.0 for t in times)


def test_partition_of_all_links_cuts_its_channels_only() -> None:
    inj = FaultInjector(FaultConfig(partitions=(Partition(0.5, 0.6),)))  # share links by default
    for src, dst in [(0, 1), (1, 0)]:
        assert inj.on_send(src, dst, 0.55) == []
        assert inj.on_send(src, dst, 0.6) == [0.6]
        assert inj.on_send(src, dst, 0.49) == [0.49]
    for src, dst in [("plant", 2), (2, "plant")]:  # a robot's own sensor and motors keep going
        assert inj.on_send(src, dst, 0.55) == [0.55]
    every = Partition(0.5, 0.6, channels=frozenset(CHANNELS))
    inj = FaultInjector(FaultConfig(partitions=(every,)))
    for src, dst in [(0, 1), ("plant", 2), (2, "plant")]:
        assert inj.on_send(src, dst, 0.55) == []


def test_links_belong_to_the_channel_their_endpoints_say() -> None:
    assert channel_of(link("plant", 3)) == "sensor"
    assert channel_of(link(3, "plant")) == "command"
    assert channel_of(link(3, 1)) == "share"
    cfg = FaultConfig(
        channels={"sensor": LinkFaults(loss=0.5)},
        links={link(2, "plant"): LinkFaults(delay_s=0.01)},
    )
    assert cfg.for_link("plant", 0).loss == 0.5
    assert cfg.for_link(0, "plant").is_perfect() and cfg.for_link(0, 1).is_perfect()
    assert cfg.for_link(2, "plant").delay_s == 0.01
    assert not cfg.channel_is_perfect("sensor") and not cfg.channel_is_perfect("command")
    assert cfg.channel_is_perfect("share")


def test_the_fault_seed_follows_the_run_seed_unless_pinned() -> None:
    free = FaultConfig()
    assert free.resolved(0) != free.resolved(1)
    assert free.resolved(5) == FaultConfig().resolved(5)  # stable across processes
    assert FaultConfig(seed=9).resolved(0) == FaultConfig(seed=9).resolved(1) == 9


def test_a_restarted_receiver_draws_fresh_streams() -> None:
    a = injector(3, loss=0.5)
    first = [not d for d in decisions(a, "plant", 1, 200)]
    a.restart(1, incarnation=1)
    again = [not d for d in decisions(a, "plant", 1, 200)]
    assert first != again
    b = injector(3, loss=0.5)
    b.restart(1, incarnation=1)
    assert [not d for d in decisions(b, "plant", 1, 200)] == again  # still repeatable


def test_gilbert_elliott_matches_stationary_loss_and_is_bursty() -> None:
    burst = Burst(p_good_to_bad=0.05, p_bad_to_good=0.25, loss_in_good=0.01, loss_in_bad=0.9)
    inj = injector(burst=burst)
    lost = [not d for d in decisions(inj, 0, 1, 100000)]
    rate = sum(lost) / len(lost)
    assert abs(burst.stationary_loss() - (1 / 6 * 0.9 + 5 / 6 * 0.01)) < 1e-12
    assert abs(rate - burst.stationary_loss()) < 0.01
    after_loss = [b for a, b in itertools.pairwise(lost) if a]
    assert sum(after_loss) / len(after_loss) > 2 * rate  # losses come in bursts


def test_same_seed_same_decisions_regardless_of_interleaving() -> None:
    kw = {
        "loss": 0.2,
        "delay_s": 0.01,
        "jitter_s": 0.004,
        "duplicate": 0.05,
        "reorder": 0.05,
        "burst": Burst(0.02, 0.3),
    }
    a, b = injector(7, **kw), injector(7, **kw)
    links = [(0, 1), (1, 0), (0, 2), ("plant", 1)]
    seq_a = {lk: [a.on_send(*lk, i * 0.01) for i in range(500)] for lk in links}
    seq_b = {lk: [] for lk in links}
    for i in range(500):  # round-robin instead of link by link
        for lk in reversed(links):
            seq_b[lk].append(b.on_send(*lk, i * 0.01))
    assert seq_a == seq_b
    # ids are normalised: agent 0 and "0" are the same endpoint
    c = injector(7, **kw)
    assert [c.on_send("0", "1", i * 0.01) for i in range(500)] == seq_a[(0, 1)]


def test_different_seeds_and_links_are_independent() -> None:
    def lost(inj, src, dst):
        return [not d for d in decisions(inj, src, dst, 20000)]

    inj = injector(3, loss=0.5)
    l01, l10, l02 = lost(inj, 0, 1), lost(inj, 1, 0), lost(inj, 0, 2)
    other_seed = lost(injector(4, loss=0.5), 0, 1)
    for other in (l10, l02, other_seed):
        agree = sum(x == y for x, y in zip(l01, other, strict=True)) / len(l01)
        assert abs(agree - 0.5) < 0.02  # what independent fair coins give


def test_loss_decisions_do_not_depend_on_other_faults() -> None:
    plain = [not d for d in decisions(injector(5, loss=0.3), 0, 1, 2000)]
    busy = [
        not d
        for d in decisions(
            injector(5, loss=0.3, delay_s=0.1, jitter_s=0.05, duplicate=0.2, reorder=0.3),
            0,
            1,
            2000,
        )
    ]
    assert plain == busy


def test_delay_queue_releases_in_time_order_and_holds_until_due() -> None:
    q: DelayQueue[str] = DelayQueue()
    for due, item in [(3.0, "c"), (1.0, "a"), (2.0, "b1"), (2.0, "b2"), (5.0, "e")]:
        q.push(due, item)
    assert q.pop_due(0.5) == [] and q.next_due() == 1.0
    assert [h.item for h in q.pop_due(2.0)] == ["a", "b1", "b2"]
    assert [h.item for h in q.pop_due(4.99)] == ["c"]
    assert len(q) == 1 and [h.item for h in q.pop_due(5.0)] == ["e"]
    assert q.next_due() is None
