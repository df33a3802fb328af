"""formation/loop.py: the tick loop both runners share (membership, what an agent drops)."""

from __future__ import annotations

import math

from bus.messages import NeighbourShare, SensorReading
from formation.loop import (
    NEVER,
    AgentLoop,
    ProcessEvent,
    awaited,
    schedule,
    silent_windows,
    unseen,
)
from formation.scenario import load


def share(sender: int, tick: int) -> NeighbourShare:
    return NeighbourShare(tick, tick * 0.005, sender, (0.0, 0.0), (0.0, 0.0), False, 0, False)


def test_silent_windows_start_one_protocol_period_before_a_crash_or_a_pause() -> None:
    events = [
        ProcessEvent(600, "pause", 2),
        ProcessEvent(1200, "resume", 2),
        ProcessEvent(300, "crash", 1),
        ProcessEvent(500, "restart", 1),
        ProcessEvent(900, "crash", 0),  # never back
    ]
    windows = silent_windows(sorted(events, key=lambda e: e.tick), every=10)
    assert windows == {1: [(290, 500)], 2: [(590, 1200)], 0: [(890, NEVER)]}


def test_the_schedule_of_a_scenario_gives_the_windows_of_its_faults() -> None:
    sc = load("paper", {"faults.pauses": [{"agent": 2, "at_s": 3.0, "pause_s": 3.0}]})
    events = schedule(sc.fault_config, sc.control_period, sc.ticks)
    a, b = (e.tick for e in events)
    assert silent_windows(events, sc.formation_every) == {2: [(a - sc.formation_every, b)]}


def test_shares_around_a_senders_pause_and_around_its_own_are_dropped_in_both_runners() -> None:
    """The last share before a pause may or may not reach anyone in a distributed run
    (the sender can be stopped before it is flushed): both runners drop it."""
    sc = load("paper", {"faults.pauses": [{"agent": 2, "at_s": 3.0, "pause_s": 3.0}]})
    every = sc.formation_every
    events = schedule(sc.fault_config, sc.control_period, sc.ticks)
    a, b = (e.tick for e in events)
    windows = silent_windows(events, every)
    q = (a - 1) // every * every  # agent 2's last protocol tick before it is stopped

    hearer = AgentLoop(sc.agents[0], sc.fault_config, 0, silent=windows)
    for tick in (q - every, q, b):
        hearer.offer_share(share(2, tick))
    assert hearer.counters.shares_discarded == 1  # only the share of q
    frozen = AgentLoop(sc.agents[2], sc.fault_config, 0, silent=windows)
    for tick in (q - every, q, a + every, b):
        frozen.offer_share(share(0, tick))
    assert frozen.counters.shares_discarded == 2  # what it may have missed while stopped


def test_a_hearer_does_not_wait_for_a_share_the_sender_may_not_have_sent() -> None:
    sc = load("paper", {"faults.crashes": [{"agent": 1, "at_s": 3.0, "down_s": 2.0}]})
    every = sc.formation_every
    events = schedule(sc.fault_config, sc.control_period, sc.ticks)
    crash = events[0].tick
    q = (crash - 1) // every * every
    loop = AgentLoop(sc.agents[0], sc.fault_config, 0, silent=silent_windows(events, every))
    roster = tuple((i, 0) for i in range(sc.n_agents))  # agent 1 a member at both ticks

    def raw(tick: int) -> SensorReading:
        return SensorReading(tick, tick * sc.control_period, 0, False, (0.0,) * 8, roster=roster)

    assert loop.wait_sources(raw(q + every)) == {"2"}
    assert loop.wait_sources(raw(q)) == {"1", "2"}


def test_a_wait_holds_on_to_a_restarted_member_until_it_is_seen_alive_in_its_new_life() -> None:
    """formation.loop.awaited: agent 1 restarted at tick 900 is a member again before its
    liveliness reaches this agent; the wait holds on to it (not to skip its share). Seen
    alive and gone again, it is not waited for (a death)."""
    seen: dict[str, int] = {}
    assert awaited({"0", "1", "2"}, ((0, 0), (1, 0), (2, 0)), seen) == {"0", "1", "2"}
    assert awaited({"0", "2"}, ((0, 0), (2, 0)), seen) == {"0", "2"}  # crashed: not a member
    restarted = ((0, 0), (1, 900), (2, 0))
    assert awaited({"0", "2"}, restarted, seen) == {"0", "1", "2"}  # not seen yet: waited for
    assert awaited({"0", "1", "2"}, restarted, seen) == {"0", "1", "2"}
    assert seen["1"] == 900
    assert awaited({"0", "2"}, restarted, seen) == {"0", "2"}  # seen in this life, now gone


def test_a_share_waits_for_a_restarted_hearer_to_be_seen_alive_in_its_new_life() -> None:
    """formation.loop.unseen: agent 1, restarted at tick 900, is a member before its token
    reaches agent 0; until it does, agent 0's share could be routed past its new subscriber
    (the crash test's rare digest mismatch). Seen once, or gone again, it holds nothing."""
    seen: dict[str, int] = {}
    hearers = {"1", "2"}
    assert unseen({"1", "2"}, ((0, 0), (1, 0), (2, 0)), seen, hearers) == set()
    assert unseen({"2"}, ((0, 0), (2, 0)), seen, hearers) == set()  # crashed: no member
    restarted = ((0, 0), (1, 900), (2, 0))
    assert unseen({"2"}, restarted, seen, hearers) == {"1"}  # its old life does not count
    assert unseen({"1", "2"}, restarted, seen, hearers) == set() and seen["1"] == 900
    assert unseen({"2"}, restarted, seen, hearers) == set()  # seen in this life, gone since
    assert unseen({"2"}, ((0, 0), (1, 900), (2, 0), (3, 950)), seen, hearers) == set()


def test_an_agents_samples_say_when_its_filter_relaxed_barriers_and_it_was_boxed_in() -> None:
    # Robots 1 and 2 close on robot 0 from both sides, 0.25 m from it (surface to surface):
    # no command keeps both barriers (tests/test_agent.py, the same press).
    sc = load("paper")
    loop = AgentLoop(sc.agents[0], sc.fault_config, 0)
    Ts, every = sc.control_period, sc.formation_every

    def reading(tick: int) -> SensorReading:
        state = (0.0, 0.0, 0.0, 0.0, 1.0, 0.0, math.pi / 4, 0.0)
        return SensorReading(tick, tick * Ts, 0, False, state, (), ((0, 0), (1, 0), (2, 0)))

    def tick(k: int) -> None:
        loop.offer_reading(reading(k))
        loop.tick(reading(k))

    tick(0)
    calm = loop.samples[-1]
    assert (calm.relaxed, calm.boxed) == (0, False)
    for j, side in ((1, 1.0), (2, -1.0)):
        loop.agent.receive(NeighbourShare(every - 1, (every - 1) * Ts, j,
                                          (side * (1.0 + 0.25 + Ts), 0.0), (-side, 0.0), False,
                                          0, False))  # fmt: skip
    for k in range(1, every + 1):
        tick(k)
    pressed = loop.samples[-1]
    assert pressed.tick == every and loop.agent.telemetry.safety == "robot_slack"
    assert (pressed.relaxed, pressed.boxed) == (1, True)
