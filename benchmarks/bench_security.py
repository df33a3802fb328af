"""What secure mode costs: round trips and joining, plain TCP vs mutual TLS vs TLS + ACL.

A benchmark, not a test. Three bus configurations are compared in one run:

* ``plain``: the default ``tcp/`` bus;
* ``tls``: secure mode's mutual TLS with the access control switched off
  (``access_control/enabled = false``), to separate the two costs;
* ``secure``: secure mode as it runs (mutual TLS + the run's ACL).

Round trips: the parent (the hub, role plant) publishes on ``sensor/0``; a
child process (role agent/0) echoes every message on ``command/0`` from its
subscriber callback, received through a :class:`bus.endpoint.Fifo` as the
agents do. Lock-step QoS (reliable, BLOCK, express). Configurations are
interleaved over rounds because the machine is shared.

Joining: in-process, time from ``open_session`` of a member to its link
with the hub (``wait_for_peers``), and for a hub + 4 members until the gossip
mesh is complete (every session has 4 peers).

Run: ``.venv/bin/python benchmarks/bench_security.py [--rounds 5 --seconds 0.5]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from bus import keys, session, topology
from bus.endpoint import Fifo
from bus.procs import Child
from bus.security import RunCredentials, team_roles

RUN = "bench-sec"
PING = keys.sensor(RUN, 0)
PONG = keys.command(RUN, 0)
CONFIGS = ("plain", "tls", "secure")
SIZES = (64, 4096)  # a wheel command; a large sensor reading


def bus_config(kind: str, role: str, folder: str, *, listen=None, connect=()) -> session.BusConfig:
    """The member/hub configuration for one of :data:`CONFIGS`."""
    secure = kind != "plain"
    kw = {"connect": tuple(connect)}
    if listen is not None:
        kw["listen"] = tuple(listen)
    cfg = session.BusConfig(secure=secure, **kw)
    if not secure:
        return cfg
    cfg = cfg.with_credentials(folder, role)
    if kind == "tls":
        cfg = session.BusConfig(**{**cfg.__dict__, "extra": {"access_control/enabled": False}})
    return cfg


def endpoint(kind: str) -> str:
    return topology.loopback_endpoint(secure=kind != "plain")


def pong(kind: str, hub: str, folder: str) -> None:
    """Child: echo every ping from the callback until terminated."""
    cfg = bus_config(kind, "agent/0", folder, connect=(hub,))
    with session.open_session(cfg) as s:
        pub = session.publisher(s, PONG)
        sub = s.declare_subscriber(PING, lambda sample: pub.put(sample.payload))
        print("READY", flush=True)
        threading.Event().wait()
        del sub


def measure(s: zenoh.Session, size: int, seconds: float) -> float:
    """Round trips per second with ``size``-byte payloads."""
    pub = session.publisher(s, PING)
    fifo: Fifo[object] = Fifo()
    sub = s.declare_subscriber(PONG, fifo.put)
    assert session.wait_matched(pub, 10.0), "pong never subscribed"
    data = b"x" * size
    for _ in range(200):  # warm up
        pub.put(data)
        assert fifo.get(5.0) is not None, "echo lost"
    n, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        pub.put(data)
        fifo.get(5.0)
        n += 1
    sub.undeclare()
    pub.undeclare()
    return n / elapsed


def join_times(kind: str, folder: str, repeats: int) -> tuple[list[float], list[float]]:
    """(member-to-hub link times, hub + 4 members mesh times), in seconds."""
    link, mesh = [], []
    for _ in range(repeats):
        hub = endpoint(kind)
        with session.open_session(bus_config(kind, "plant", folder, listen=(hub,))):
            t0 = time.perf_counter()
            with session.open_session(bus_config(kind, "agent/0", folder, connect=(hub,))) as m:
                assert session.wait_for_peers(m, 1, 10.0)
                link.append(time.perf_counter() - t0)
        hub = endpoint(kind)
        with contextlib.ExitStack() as stack:
            t0 = time.perf_counter()
            sessions = [
                stack.enter_context(
                    session.open_session(bus_config(kind, "plant", folder, listen=(hub,)))
                )
            ]
            for i in range(4):
                cfg = bus_config(kind, keys.agent_role(i), folder, connect=(hub,))
                sessions.append(stack.enter_context(session.open_session(cfg)))
            for s in sessions:
                assert session.wait_for_peers(s, 4, 10.0)
            mesh.append(time.perf_counter() - t0)
    return link, mesh


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pong", nargs=3, metavar=("KIND", "HUB", "FOLDER"))
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=0.5, help="per config, size and round")
    ap.add_argument("--joins", type=int, default=10, help="join measurements per config")
    ap.add_argument("--team", type=int, default=4, help="agents in the run's ACL (rules grow)")
    args = ap.parse_args()
    if args.pong:
        pong(*args.pong)
        return 0
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        folder = str(
            RunCredentials.create(Path(tmp) / "c", RUN, team_roles(max(4, args.team))).folder
        )
        sessions = {kind: _pair(stack, kind, folder) for kind in CONFIGS}
        rates: dict[tuple[str, int], list[float]] = {}
        for _ in range(args.rounds):
            for size in SIZES:
                for kind, s in sessions.items():
                    rates.setdefault((kind, size), []).append(measure(s, size, args.seconds))
        stack.close()
        joins = {kind: join_times(kind, folder, args.joins) for kind in CONFIGS}
    print(
        f"{args.rounds} rounds x {args.seconds} s per config and size, ACL for "
        f"{max(4, args.team)} agents, load average now {os.getloadavg()[0]:.2f}"
    )
    print(f"{'config':>7} {'bytes':>6} {'median rt/s':>12} {'median RTT us':>14} {'vs plain':>9}")
    for (kind, size), r in rates.items():
        med = statistics.median(r)
        base = statistics.median(rates[("plain", size)])
        print(f"{kind:>7} {size:>6} {med:>12.0f} {1e6 / med:>14.1f} {base / med:>8.2f}x")
    print(f"joining ({args.joins} each; median, max in ms):")
    for kind, (link, mesh) in joins.items():
        print(f"{kind:>7}  member->hub link {_ms(link)}   hub + 4 members full mesh {_ms(mesh)}")
    return 0


def _ms(xs: list[float]) -> str:
    return f"{1e3 * statistics.median(xs):6.1f} / {1e3 * max(xs):6.1f}"


def _pair(stack: contextlib.ExitStack, kind: str, folder: str) -> zenoh.Session:
    """A hub session (role plant) and its pong child (role agent/0)."""
    hub = endpoint(kind)
    cfg = bus_config(kind, "plant", folder, listen=(hub,))
    s = stack.enter_context(session.open_session(cfg))
    child = stack.enter_context(Child([sys.executable, __file__, "--pong", kind, hub, folder]))
    child.wait_line("READY", 15.0)
    return s


if __name__ == "__main__":
    raise SystemExit(main())
