"""bus.faults: statistics, determinism, delay queue and scenario parsing."""

from __future__ import annotations

import itertools
import json
import statistics
import tomllib

import pytest

from bus.faults import (
    Burst,
    DelayQueue,
    FaultConfig,
    FaultConfigError,
    FaultInjector,
    LinkFaults,
    LinkReceiver,
    Partition,
    from_dict,
    link,
)


def injector(seed: int = 1, **faults) -> FaultInjector:
    return FaultInjector(FaultConfig(seed=seed, default=LinkFaults(**faults)))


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
    rx: LinkReceiver[int] = LinkReceiver(inj, 1)
    order: list[int] = []
    for i in range(n):
        rx.offer(0, i * dt, i)
        order += rx.release(i * dt)
    order += rx.release(float("inf"))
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


def test_partition_all_cuts_every_link() -> None:
    inj = FaultInjector(FaultConfig(partitions=(Partition(0.5, 0.6),)))
    for src, dst in [(0, 1), (1, 0), ("plant", 2), (2, "plant")]:
        assert inj.on_send(src, dst, 0.55) == []
        assert inj.on_send(src, dst, 0.6) == [0.6]
        assert inj.on_send(src, dst, 0.49) == [0.49]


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


def test_link_receiver_measures_delays_at_release() -> None:
    inj = injector(delay_s=0.010, loss=0.1, duplicate=0.05)
    rx: LinkReceiver[int] = LinkReceiver(inj, "1")
    got = []
    for i in range(1000):
        rx.offer(0, i * 0.001, i)
        got += rx.release(i * 0.001)
    got += rx.release(10.0)  # flush late
    s = inj.stats(0, 1)
    assert s.delivered == len(got) == s.sent - s.dropped + s.duplicated
    summary = s.to_dict()
    assert summary["median_s"] == pytest.approx(0.010, abs=0.0011)
    assert summary["max_s"] == pytest.approx(10.0 - 0.999, abs=0.01)  # the flushed tail
    json.dumps(inj.to_dict())
    assert inj.to_dict()["totals"]["sent"] == 1000


def test_link_receiver_release_with_source() -> None:
    rx: LinkReceiver[str] = LinkReceiver(injector(), 9)
    rx.offer(0, 0.0, "x")
    rx.offer("plant", 0.0, "y")
    assert rx.release_with_source(0.0) == [(0, "x"), ("plant", "y")]


SCENARIO = """
[faults]
seed = 42
loss = 0.05
delay_ms = 20
jitter_ms = 5
jitter = "normal"
duplicate = 0.01
reorder = 0.02
reorder_ms = 40
channels = ["share", "sensor"]

[faults.burst]
p_good_to_bad = 0.01
p_bad_to_good = 0.3
loss_in_bad = 0.8

[[faults.links]]
src = 0
dst = 1
loss = 0.5

[[faults.links]]
src = "plant"
dst = 2
delay_ms = 100

[[faults.partitions]]
links = [[0, 1], [1, 0]]
start_s = 5.0
end_s = 8.0

[[faults.partitions]]
links = "all"
start_s = 10
end_s = 10.5
"""


def test_from_dict_parses_a_full_section() -> None:
    cfg = from_dict(tomllib.loads(SCENARIO)["faults"])
    assert cfg.seed == 42 and cfg.channels == {"share", "sensor"}
    assert cfg.applies_to("sensor") and not cfg.applies_to("command")
    d = cfg.default
    assert (d.loss, d.delay_s, d.jitter_s, d.jitter) == (0.05, 0.02, 0.005, "normal")
    assert (d.duplicate, d.reorder, d.reorder_delay_s) == (0.01, 0.02, 0.04)
    assert d.burst == Burst(0.01, 0.3, 0.0, 0.8)
    over = cfg.for_link(0, 1)
    assert over.loss == 0.5 and over.delay_s == 0.02 and over.burst == d.burst  # inherits
    assert cfg.for_link("plant", 2).delay_s == pytest.approx(0.1)
    assert cfg.for_link(1, 0) is d
    p0, p1 = cfg.partitions
    assert p0.links == {("0", "1"), ("1", "0")} and (p0.start_s, p0.end_s) == (5.0, 8.0)
    assert p1.links is None
    assert from_dict(None).is_noop() and from_dict({}).is_noop()


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"loss": 1.5}, "faults.loss: must be in [0, 1], got 1.5"),
        ({"loss": "high"}, "faults.loss: must be a number, got 'high'"),
        ({"duplicate": True}, "faults.duplicate: must be a number"),
        ({"delay_ms": -1}, "faults.delay_ms: must be >= 0, got -1"),
        ({"jitter_ms": float("nan")}, "faults.jitter_ms: must be finite"),
        ({"jitter": "pareto"}, "faults.jitter: must be one of"),
        ({"seed": 1.5}, "faults.seed: must be an integer"),
        ({"lossy": 0.1}, "faults.lossy: unknown key"),
        ({"channels": ["share", "radio"]}, "faults.channels: must be a list drawn from"),
        ({"burst": {"p_good_to_bad": 0.1}}, "faults.burst.p_bad_to_good: required"),
        (
            {"burst": {"p_good_to_bad": 0.1, "p_bad_to_good": 2}},
            "faults.burst.p_bad_to_good: must be in [0, 1], got 2",
        ),
        ({"burst": 0.3}, "faults.burst: must be a table"),
        ({"links": [{"src": 0}]}, "faults.links[0].dst: required"),
        (
            {"links": [{"src": 0, "dst": 1}, {"src": 0, "dst": 2, "reorder": -0.1}]},
            "faults.links[1].reorder: must be in [0, 1], got -0.1",
        ),
        (
            {"links": [{"src": 0, "dst": 1}, {"src": "0", "dst": 1}]},
            "faults.links[1]: link 0->1 given twice",
        ),
        ({"links": [{"src": -1, "dst": 1}]}, "faults.links[0].src: agent id must be >= 0"),
        ({"links": [{"src": 0, "dst": 1, "speed": 3}]}, "faults.links[0].speed: unknown key"),
        ({"links": {"src": 0}}, "faults.links: must be an array of tables"),
        (
            {"partitions": [{"links": "all", "start_s": 3, "end_s": 2}]},
            "faults.partitions[0].end_s: must be > start_s (3.0), got 2",
        ),
        ({"partitions": [{"links": "all", "start_s": 3}]}, "faults.partitions[0].end_s: required"),
        (
            {"partitions": [{"links": [[0, 1, 2]], "start_s": 0, "end_s": 1}]},
            "faults.partitions[0].links[0]: must be a [src, dst] pair",
        ),
        (
            {"partitions": [{"links": "some", "start_s": 0, "end_s": 1}]},
            'faults.partitions[0].links: must be "all" or a list',
        ),
    ],
)
def test_from_dict_errors_name_the_key(section: dict, message: str) -> None:
    with pytest.raises(FaultConfigError) as err:
        from_dict(section)
    assert str(err.value).startswith(message), str(err.value)


def test_from_dict_uses_the_where_prefix() -> None:
    with pytest.raises(FaultConfigError, match=r"^scenario\.faults\.loss: "):
        from_dict({"loss": 2}, "scenario.faults")
