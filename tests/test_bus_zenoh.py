"""Real Zenoh sessions on 127.0.0.1, multicast scouting off.

Every test uses fresh ports (free_tcp_port) and a fresh run id; every child
process is stopped by its context manager; waits are on events/conditions
with timeouts, never sleeps. Measured figures are printed (see with -s).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from bus import keys
from bus.delivery import Inbox
from bus.endpoint import Fifo, Subscription
from bus.faults import FaultConfig, FaultInjector, LinkFaults
from bus.liveliness import AliveWatcher, declare_alive
from bus.messages import (
    Control,
    ControlKind,
    NeighbourShare,
    SensorReading,
    WheelCommand,
    decode,
    encode,
)
from bus.procs import python_child, start_router_on_a_free_port
from bus.runtime import zenoh_runtime
from bus.session import BusConfig, open_session, publisher, wait_for_peers, wait_matched
from bus.topology import client_config, hub_config, loopback_endpoint, member_config

pytestmark = pytest.mark.timeout(60)

WAIT = 10.0  # generous: the 2-core machine may be busy with other work

CHILD_PUBLISH = r"""
import sys, threading
import numpy as np
from bus import keys, session
from bus.messages import NeighbourShare, encode
run, agent, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
with session.open_session(session.BusConfig.from_env()) as s:
    pub = session.publisher(s, keys.share(run, agent))
    if not session.wait_matched(pub, 10):
        sys.exit("no subscriber matched")
    for i in range(n):
        pos = np.array([i, -i], float)
        pub.put(encode(NeighbourShare(i, i * 0.01, agent, pos, pos / 3, i % 2 == 0, 1, False)))
    print("SENT", flush=True)
    threading.Event().wait()  # hold the session: close() right after a burst drops its tail
"""

CHILD_ALIVE = r"""
import sys, threading
from bus import session
from bus.liveliness import declare_alive
with session.open_session(session.BusConfig.from_env()) as s:
    token = declare_alive(s, sys.argv[1], sys.argv[2])
    print("READY", flush=True)
    threading.Event().wait()
"""


def share(agent: int, tick: int) -> NeighbourShare:
    pos = np.array([tick, -tick], float)
    return NeighbourShare(tick, tick * 0.01, agent, pos, pos / 3, tick % 2 == 0, 1, False)


def drain(fifo: Fifo, n: int, timeout: float = WAIT) -> list:
    """The next ``n`` items of ``fifo``; fails if they do not all arrive in time."""
    deadline = time.monotonic() + timeout
    out = []
    while len(out) < n:
        item = fifo.get(max(0.0, deadline - time.monotonic()))
        assert item is not None, f"only {len(out)} of {n} arrived within {timeout} s"
        out.append(item)
    return out


@pytest.fixture
def run() -> str:
    return keys.new_run_id()


def subscribe_fifo(session, key: str, **kw):
    """A subscription feeding a new Fifo (what these tests listen with)."""
    fifo: Fifo = Fifo()
    return Subscription(session, key, fifo.sink, **kw), fifo


@pytest.fixture
def hub() -> Iterator[tuple[str, zenoh.Session]]:
    """The process-owned listening peer (plays the plant) on a fresh port."""
    endpoint = loopback_endpoint()
    with open_session(hub_config(endpoint)) as s:
        yield endpoint, s


def test_pub_sub_between_two_sessions_in_one_process(hub, run) -> None:
    endpoint, plant = hub
    with open_session(member_config(endpoint)) as agent:
        assert wait_for_peers(agent, 1, WAIT)
        sub, inbox = subscribe_fifo(plant, keys.any_command(run))
        pub = publisher(agent, keys.command(run, 4))
        assert pub.congestion_control == zenoh.CongestionControl.BLOCK
        assert wait_matched(pub, WAIT)
        sent = [WheelCommand(i, i * 0.01, 4, np.array([np.pi * i, -1e-300])) for i in range(200)]
        for msg in sent:
            pub.put(encode(msg))
        got = drain(inbox, 200)
        assert [encode(m) for m in got] == [encode(m) for m in sent]  # in order, bit-exact
        assert sub.stats.accepted == 200 and sub.stats.rejected == 0


def test_agents_hear_each_other_through_the_gossip_mesh(hub, run) -> None:
    endpoint, _plant = hub
    t0 = time.monotonic()
    agents = [open_session(member_config(endpoint)) for _ in range(3)]
    try:
        inboxes = [subscribe_fifo(a, keys.any_share(run))[1] for a in agents]
        pubs = [publisher(a, keys.share(run, i)) for i, a in enumerate(agents)]
        # What the agents do before their first share: a token declared after the
        # subscribers, and every other agent's token seen. Declarations travel in order on
        # a link, so an agent that sees another's token knows its subscriber too: a
        # publication can no longer race the subscriber's declaration (matching alone
        # can: each publisher matches its own session's subscriber at once; traced, 599
        # of 600 arrived in a loaded full suite).
        watchers = [AliveWatcher(a, run) for a in agents]
        tokens = [declare_alive(a, run, keys.agent_role(i)) for i, a in enumerate(agents)]
        roles = {keys.agent_role(i) for i in range(3)}
        assert all(w.wait_alive(roles, WAIT) for w in watchers)
        for p in pubs:
            assert wait_matched(p, WAIT)
        # A peer does not forward between two peers, so the others' matching
        # means direct links exist: every agent must reach both others.
        assert all(wait_for_peers(a, 3, WAIT) for a in agents)
        meshed = time.monotonic() - t0
        for tick in range(200):
            for i, p in enumerate(pubs):
                p.put(encode(share(i, tick)))
        for i, inbox in enumerate(inboxes):
            got = drain(inbox, 3 * 200)  # its own shares are delivered locally too
            for sender in range(3):
                ticks = [m.tick for m in got if m.agent_id == sender]
                assert ticks == list(range(200)), (i, sender)  # complete and in order
        assert all(len(a.info.links()) == 3 for a in agents)  # one link per pair
        print(f"\n3 agents + hub meshed and delivering in {meshed * 1000:.0f} ms")
        for token, w in zip(tokens, watchers):
            token.undeclare()
            w.close()
    finally:
        for a in agents:
            a.close()


def test_pub_sub_between_two_processes(hub, run) -> None:
    endpoint, plant = hub
    _sub, inbox = subscribe_fifo(plant, keys.any_share(run))
    env = member_config(endpoint).to_env()  # the child configures itself from the env
    t0 = time.monotonic()
    with python_child(CHILD_PUBLISH, run, "7", "500", env=env) as child:
        got = drain(inbox, 500)
        elapsed = time.monotonic() - t0
        child.wait_line("SENT", WAIT)
    assert [m.tick for m in got] == list(range(500))
    assert all(encode(m) == encode(share(7, m.tick)) for m in got)
    print(f"\nchild start + 500 shares across processes: {elapsed:.2f} s")


CHILD_THREADS = r"""
import json, os, sys
os.environ.pop("ZENOH_RUNTIME", None)  # a fresh process's environment (this test's leaks in)
if len(sys.argv) > 3:
    os.environ["ZENOH_RUNTIME"] = sys.argv[3]
from bus.session import BusConfig, BusConfigError, open_session
threads = int(sys.argv[1])
try:
    s = open_session(BusConfig(threads=threads))
except BusConfigError as exc:
    print("RESULT", json.dumps({"refused": str(exc)}), flush=True)
    sys.exit(0)
import time
def names():  # a thread names itself once started: wait for Zenoh's to have
    tasks = os.listdir("/proc/self/task")
    return {open(f"/proc/self/task/{t}/comm").read().strip().split("-")[0] for t in tasks}
expected = set(sys.argv[2].split(","))
deadline = time.monotonic() + 10
while not expected <= names() and time.monotonic() < deadline:
    time.sleep(0.01)
found = sorted(names())
try:
    open_session(BusConfig(threads=threads + 1)).close()
    second = "opened"
except BusConfigError as exc:
    second = str(exc)
open_session(BusConfig(threads=threads + 1), exact_threads=False).close()  # a launcher's
print("RESULT", json.dumps({"names": found, "second": second}), flush=True)
s.close()
"""


def _threads_child(*args: str) -> dict:
    with python_child(CHILD_THREADS, *args) as child:
        line = child.wait_line("RESULT", WAIT)
        assert child.proc.wait(WAIT) == 0, child.output
    return json.loads(line.split(" ", 1)[1])


def test_bus_threads_are_the_threads_zenoh_runs_on_and_a_later_ask_is_refused() -> None:
    """threads = 1: a session's process runs Zenoh's receive, accept, application and network
    work on one thread (named rx-0 by Zenoh) instead of three or more; 0 leaves Zenoh's own.
    Zenoh reads it once per process: a second session asking for another count is refused,
    and so is a ZENOH_RUNTIME in the environment that disagrees."""
    one = _threads_child("1", "rx")  # the child waits for these thread names
    assert set(one["names"]) - {"python"} == {"rx"}
    assert one["second"].startswith("threads: 2 asked, but this process's Zenoh already runs")
    default = _threads_child("0", "app,acc,net")
    assert {"app", "acc", "net"} <= set(default["names"])
    assert "already runs with its own runtimes" in default["second"]
    refused = _threads_child("2", "rx", "(rx: (worker_threads: 3))")["refused"]
    assert refused.startswith("threads: 2 and ZENOH_RUNTIME='(rx: (worker_threads: 3))'")
    # What a parent process of the run set (children inherit os.environ) is not the user's:
    # a child whose configuration says 0 runs Zenoh's own runtimes.
    inherited = _threads_child("0", "app,acc,net", str(zenoh_runtime(1)))
    assert {"app", "acc", "net"} <= set(inherited["names"])


def raw_cases(agent: int) -> list[tuple[str, bytes]]:
    good = encode(share(agent, 0))
    bad_version = bytearray(good)
    bad_version[2] += 1
    nan = encode(NeighbourShare(0, float("nan"), agent, np.zeros(2), np.zeros(2), False, 0, False))
    return [
        ("garbage", b"\x00\xffnot a message"),
        ("empty", b""),
        ("truncated", good[:-5]),
        ("wrong version", bytes(bad_version)),
        ("non-finite", nan),
        ("other agent's id", encode(share(agent + 1, 0))),
        ("wrong kind", encode(WheelCommand(0, 0.0, agent, np.zeros(2)))),
    ]


def test_malformed_payloads_are_counted_and_ignored(hub, run, caplog) -> None:
    endpoint, plant = hub
    caplog.set_level(logging.WARNING, logger="bus.endpoint")
    with open_session(member_config(endpoint)) as agent:
        sub, inbox = subscribe_fifo(plant, keys.any_share(run))
        key = keys.share(run, 2)
        pub = publisher(agent, key)
        assert wait_matched(pub, WAIT)
        cases = raw_cases(2)
        for tick, (_name, blob) in enumerate(cases, start=1):
            pub.put(encode(share(2, tick)))
            pub.put(blob)
        pub.put(encode(share(2, 99)))
        got = drain(inbox, len(cases) + 1)
        assert [m.tick for m in got] == [*range(1, len(cases) + 1), 99]
        # a further, still-good message proves the subscriber kept running
        pub.put(encode(share(2, 100)))
        assert drain(inbox, 1)[0].tick == 100
    assert sub.stats.rejected == len(cases)
    assert sub.stats.reasons == {"MessageError": 5, "MismatchError": 2}
    assert sub.stats.accepted == len(cases) + 2
    lines = [r.getMessage() for r in caplog.records if r.name == "bus.endpoint"]
    assert len(lines) == 5  # first five per key, then rate-limited
    assert all(key in line and "from sender 2" in line for line in lines)


def test_foreign_keys_on_a_wildcard_are_rejected(hub, run) -> None:
    endpoint, plant = hub
    with open_session(member_config(endpoint)) as agent:
        sub, inbox = subscribe_fifo(plant, keys.everything(run))
        prefix = f"formation/{run}/"
        pub_bad = agent.declare_publisher(prefix + "radio/1")
        pub_good = publisher(agent, keys.share(run, 1))
        assert wait_matched(pub_bad, WAIT) and wait_matched(pub_good, WAIT)
        pub_bad.put(encode(share(1, 0)))
        pub_good.put(encode(share(1, 1)))
        assert drain(inbox, 1)[0].tick == 1
        # two publishers: the foreign message may be counted after the good one arrived
        deadline = time.monotonic() + WAIT
        while not sub.stats.reasons and time.monotonic() < deadline:
            threading.Event().wait(0.001)
    assert sub.stats.reasons == {"BusKeyError": 1}


def test_two_run_ids_do_not_see_each_other(hub) -> None:
    endpoint, plant = hub
    run_a = keys.new_run_id()
    run_b = run_a + "x"  # a prefix of the other: chunk boundaries must still separate them
    with open_session(member_config(endpoint)) as agent:
        _, inbox_a = subscribe_fifo(plant, keys.any_share(run_a))
        _, inbox_b = subscribe_fifo(plant, keys.any_share(run_b))
        pub_a = publisher(agent, keys.share(run_a, 1))
        pub_b = publisher(agent, keys.share(run_b, 1))
        assert wait_matched(pub_a, WAIT) and wait_matched(pub_b, WAIT)
        for tick in range(50):
            pub_a.put(encode(share(1, tick)))
        pub_b.put(encode(share(1, 1000)))  # sentinel: same link, same priority, so it is last
        assert drain(inbox_b, 1)[0].tick == 1000
        assert [m.tick for m in drain(inbox_a, 50)] == list(range(50))
        assert inbox_b.get_nowait() is None and inbox_a.get_nowait() is None


def test_liveliness_token_disappears_when_its_process_is_killed(hub, run) -> None:
    endpoint, plant = hub
    env = member_config(endpoint).to_env()
    with AliveWatcher(plant, run) as watcher:
        with python_child(CHILD_ALIVE, run, "agent/3", env=env) as child:
            child.wait_line("READY", WAIT)
            assert watcher.wait_alive(["agent/3"], WAIT)
            t_kill = time.monotonic()
            os.kill(child.pid, signal.SIGKILL)
            assert watcher.wait_gone(["agent/3"], WAIT)
        gone = watcher.last_event("agent/3", joined=False).t - t_kill
    assert [(e.role, e.joined) for e in watcher.events()] == [("agent/3", True), ("agent/3", False)]
    assert gone < 1.0
    print(f"\nliveliness token gone {gone * 1000:.1f} ms after SIGKILL")


def test_liveliness_of_a_frozen_process_ends_after_the_lease(hub, run) -> None:
    endpoint, plant = hub
    cfg = member_config(endpoint)
    with (
        AliveWatcher(plant, run) as watcher,
        python_child(CHILD_ALIVE, run, "recorder", env=cfg.to_env()) as child,
    ):
        child.wait_line("READY", WAIT)
        assert watcher.wait_alive(["recorder"], WAIT)
        t_stop = time.monotonic()
        os.kill(child.pid, signal.SIGSTOP)
        assert watcher.wait_gone(["recorder"], WAIT)
        gone = watcher.last_event("recorder", joined=False).t - t_stop
        assert watcher.gone_for("recorder") > 0.0 and watcher.gone_for("agent/9") == 0.0
        t_cont = time.monotonic()
        os.kill(child.pid, signal.SIGCONT)
        assert watcher.wait_alive(["recorder"], WAIT)  # it reconnects by itself
        assert watcher.gone_for("recorder") == 0.0  # back: no longer counted as missing
        back = watcher.last_event("recorder", joined=True).t - t_cont
    lease = cfg.lease_ms / 1000
    assert 0.5 * lease < gone < 2.5 * lease
    print(
        f"\nSIGSTOP: token gone after {gone:.3f} s (lease {lease} s); "
        f"back {back * 1000:.0f} ms after SIGCONT"
    )


def test_client_mode_through_a_router_process(run) -> None:
    t0 = time.monotonic()
    child, router = start_router_on_a_free_port()
    with child:
        started = time.monotonic() - t0
        with (
            open_session(client_config(router)) as plant,
            open_session(client_config(router)) as agent,
            AliveWatcher(plant, run) as watcher,
        ):
            assert plant.info.routers_zid() and not plant.info.peers_zid()
            _sub, inbox = subscribe_fifo(plant, keys.any_sensor(run))
            token = declare_alive(agent, run, keys.agent_role(0))
            assert watcher.wait_alive(["agent/0"], WAIT)
            pub = publisher(agent, keys.sensor(run, 0))
            assert wait_matched(pub, WAIT)
            msg = SensorReading(3, 0.03, 0, False, np.arange(8.0), np.ones((2, 5)))
            pub.put(encode(msg))
            assert encode(drain(inbox, 1)[0]) == encode(msg)
            token.undeclare()
            assert watcher.wait_gone(["agent/0"], WAIT)
    print(f"\nrouter process ready in {started:.2f} s")


def test_a_router_whose_port_is_taken_before_it_listens_gets_another(monkeypatch) -> None:
    import socket

    import bus.topology

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        first = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        picks = iter([first])
        real = bus.topology.loopback_endpoint
        monkeypatch.setattr(bus.topology, "loopback_endpoint", lambda: next(picks, None) or real())
        child, endpoint = start_router_on_a_free_port()
        with child:
            assert endpoint != first
            with open_session(client_config(endpoint)) as s:
                assert s.info.routers_zid()


def test_faults_at_the_receiver_match_the_pure_injector(hub, run) -> None:
    endpoint, plant = hub
    config = FaultConfig(channels={"share": LinkFaults(loss=0.3, delay_s=0.02, duplicate=0.1)})
    period = 0.01
    rx: Inbox[NeighbourShare] = Inbox(FaultInjector(config, 11), "0", period)
    seen: Fifo[int] = Fifo()

    def on_share(sender: keys.Id, msg: NeighbourShare) -> None:
        rx.offer(str(sender), msg.tick, msg.t, msg)  # sim time from the message: repeatable
        seen.put(msg.tick)

    with (
        open_session(member_config(endpoint)) as agent,
        Subscription(plant, keys.any_share(run), on_share),
    ):
        pub = publisher(agent, keys.share(run, 1))
        assert wait_matched(pub, WAIT)
        for tick in range(300):
            pub.put(encode(share(1, tick)))
        drain(seen, 300)
    released = rx.release(1e6)
    assert {src for src, _ in released} == {"1"}
    delivered = [m.tick for _, m in released]
    oracle = FaultInjector(config, 11)
    expected = [(t, tick) for tick in range(300) for t in oracle.on_send(1, 0, tick * period)]
    assert sorted(delivered) == sorted(tick for _, tick in expected)
    assert 0.6 * 300 < len(delivered) < 0.85 * 300


def test_control_messages_check_their_sender(hub, run) -> None:
    endpoint, plant = hub
    with open_session(member_config(endpoint)) as launcher:
        sub, inbox = subscribe_fifo(plant, keys.any_control(run))
        pub = publisher(launcher, keys.control(run, keys.LAUNCHER))
        assert wait_matched(pub, WAIT)
        pub.put(encode(Control(ControlKind.START, -1, 0)))  # claims to be the plant
        pub.put(encode(Control(ControlKind.START, -2, 0, "go")))
        assert decode(encode(drain(inbox, 1)[0])) == Control(ControlKind.START, -2, 0, "go")
    assert sub.stats.rejected == 1


def test_bus_config_from_env_reaches_zenoh(hub, run, monkeypatch) -> None:
    endpoint, _plant = hub
    for name, value in member_config(endpoint).to_env().items():
        monkeypatch.setenv(name, value)
    with open_session() as agent:  # no config given: defaults + environment
        assert wait_for_peers(agent, 1, WAIT)
    assert BusConfig.from_env().connect == (endpoint,)


def test_a_buggy_decoder_or_sink_does_not_stop_the_subscription(hub, run) -> None:
    endpoint, plant = hub
    inbox: Fifo[bytes] = Fifo()

    def decoder(blob: bytes) -> bytes:
        if blob == b"boom":
            raise ZeroDivisionError("decoder bug")
        return blob

    def sink(_sender: keys.Id, blob: bytes) -> None:
        if blob == b"sink fails":
            raise RuntimeError("sink bug")
        inbox.put(blob)

    key = keys.telemetry(run, 1)
    with (
        open_session(member_config(endpoint)) as agent,
        Subscription(plant, key, sink, decoder=decoder, check=None) as sub,
    ):
        assert publisher(agent, key).congestion_control == zenoh.CongestionControl.DROP
        pub = publisher(agent, key, reliable=True)  # this test must not lose anything
        assert wait_matched(pub, WAIT)
        for blob in (b"boom", b"sink fails", b"ok"):
            pub.put(blob)
        assert inbox.get(WAIT) == b"ok"
    stats = sub.snapshot()
    assert stats["reasons"] == {"ZeroDivisionError": 1} and stats["sink_errors"] == 1
    assert stats["accepted"] == 2 and stats["received"] == 3
