"""Zenoh round trips per second between two processes (a benchmark, not a test).

The parent pings, a child process (this file with ``--pong``) echoes every
ping from its subscriber callback. The parent receives the echo three ways:

* ``callback+cond``: callback subscriber pushing into a :class:`bus.endpoint.Fifo`,
  the main thread blocked in ``Fifo.get`` (what the agents do);
* ``handler.recv``: Zenoh's default FIFO handler, blocking ``recv()``;
* ``busy-poll``: the same handler polled with ``try_recv()`` in a spin loop.

Each is measured with and without ``transport/unicast/lowlatency``, and
publishers use the lock-step QoS (reliable, BLOCK, express). Also measures
a DROP vs BLOCK flood. Run: ``.venv/bin/python benchmarks/bench_bus.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import threading
import time

import numpy as np
import zenoh

from bus import keys, session, topology
from bus.endpoint import Fifo
from bus.messages import WheelCommand, encode
from bus.procs import Child

RUN = "bench"
PING = keys.command(RUN, 0)
PONG = keys.sensor(RUN, 0)
PAYLOAD = encode(WheelCommand(0, 0.0, 0, np.array([0.1, -0.2])))


def pong(endpoint: str, lowlatency: bool) -> None:
    """Child: echo every ping from the callback until stdin-less parent kills us."""
    cfg = topology.member_config(endpoint, lowlatency=lowlatency)
    with session.open_session(cfg) as s:
        pub = session.publisher(s, PONG)
        sub = s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        flood = s.declare_subscriber(keys.telemetry(RUN, 0), _counter(s))
        print("READY", flush=True)
        threading.Event().wait()  # until terminated
        del sub, flood


SLOW_RECEIVER_S = 20e-6  # per flood message: a subscriber doing some work


def _counter(s: zenoh.Session):
    """Count flood messages; reply with the count when asked (payload b'?')."""
    n = [0]
    reply = session.publisher(s, keys.control(RUN, 0))

    def on(sample: zenoh.Sample) -> None:
        if sample.payload.to_bytes() == b"?":
            reply.put(str(n[0]).encode())
            n[0] = 0
            return
        n[0] += 1
        t = time.perf_counter()
        while time.perf_counter() - t < SLOW_RECEIVER_S:
            pass

    return on


def measure(s: zenoh.Session, how: str, seconds: float) -> float:
    """Round trips per second for one receive style."""
    pub = session.publisher(s, PING)
    if how == "callback+cond":
        fifo: Fifo[object] = Fifo()
        sub = s.declare_subscriber(PONG, fifo.put)
        recv = fifo.get
    else:
        sub = s.declare_subscriber(PONG)
        recv = sub.recv if how == "handler.recv" else _spin(sub)
    assert session.wait_matched(pub, 5.0), "pong never subscribed"
    for _ in range(200):  # warm up
        pub.put(PAYLOAD)
        recv()
    n, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        pub.put(PAYLOAD)
        recv()
        n += 1
    sub.undeclare()
    pub.undeclare()
    return n / elapsed


def _spin(sub: zenoh.Subscriber):
    def recv() -> object:
        while (sample := sub.try_recv()) is None:
            pass
        return sample

    return recv


def flood(s: zenoh.Session, reliable: bool, count: int, size: int) -> tuple[int, float]:
    """Send ``count`` messages of ``size`` bytes flat out; (arrived, send rate)."""
    key = keys.telemetry(RUN, 0)
    cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
    # Same priority for the flood and the question, so the question queues behind it.
    pub = s.declare_publisher(
        key, congestion_control=cc, priority=zenoh.Priority.DATA, express=False
    )
    ask = s.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA,
        express=False,
    )
    answers: Fifo[bytes] = Fifo()
    sub = s.declare_subscriber(
        keys.control(RUN, 0), lambda sample: answers.put(sample.payload.to_bytes())
    )
    assert session.wait_matched(pub, 5.0)
    data = b"x" * size
    t0 = time.perf_counter()
    for _ in range(count):
        pub.put(data)
    rate = count / (time.perf_counter() - t0)
    ask.put(b"?")
    got = answers.get(30.0)
    sub.undeclare()
    pub.undeclare()
    ask.undeclare()
    return int(got or -1), rate


def _floods(s: zenoh.Session, n: int = 50000) -> list[str]:
    lines = []
    for size in (40, 1000):
        for reliable in (False, True):
            got, rate = flood(s, reliable, n, size)
            name = "BLOCK" if reliable else "DROP "
            lines.append(
                f"  {n} x {size:>4} B {name}: {got:>6} arrived "
                f"({100 * (n - got) / n:5.1f}% lost), sent at {rate:,.0f}/s"
            )
    return lines


RECEIVES = ("callback+cond", "handler.recv", "busy-poll")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pong", metavar="ENDPOINT")
    ap.add_argument("--lowlatency", action="store_true")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=0.5, help="per config and round")
    args = ap.parse_args()
    if args.pong:
        pong(args.pong, args.lowlatency)
        return 0
    with contextlib.ExitStack() as stack:
        sessions = {low: _pair(stack, low) for low in (False, True)}
        # Interleave configs over rounds: the machine is shared, so load drifts.
        rates: dict[tuple[bool, str], list[float]] = {}
        for _ in range(args.rounds):
            for low, s in sessions.items():
                for how in RECEIVES:
                    rates.setdefault((low, how), []).append(measure(s, how, args.seconds))
        floods = _floods(sessions[False])
    print(
        f"{args.rounds} rounds x {args.seconds} s per config, "
        f"load average now {os.getloadavg()[0]:.2f}"
    )
    print(
        f"{'lowlatency':>10} {'receive':>14} {'median rt/s':>12} {'best rt/s':>10} "
        f"{'median RTT us':>14}"
    )
    for (low, how), r in rates.items():
        med = statistics.median(r)
        print(f"{low!s:>10} {how:>14} {med:>12.0f} {max(r):>10.0f} {1e6 / med:>14.1f}")
    print(f"flood into a receiver spending {SLOW_RECEIVER_S * 1e6:.0f} us per message:")
    for line in floods:
        print(line)
    return 0


def _pair(stack: contextlib.ExitStack, low: bool) -> zenoh.Session:
    """A hub session and its pong child, both with ``lowlatency=low``."""
    endpoint = topology.loopback_endpoint()
    s = stack.enter_context(session.open_session(topology.hub_config(endpoint, lowlatency=low)))
    argv = [sys.executable, __file__, "--pong", endpoint] + (["--lowlatency"] * low)
    child = stack.enter_context(Child(argv))
    child.wait_line("READY", 15.0)
    return s


if __name__ == "__main__":
    raise SystemExit(main())
