"""What the two kinds of process of a distributed run share: the world plant
(:mod:`formation.plant_node`) and one robot agent (:mod:`formation.agent_node`).

Each opens one Zenoh session (a :class:`Node`), declares its subscribers and a liveliness
token, says READY on its control key, waits for START, runs the one tick loop
(:mod:`formation.loop`) and reports DONE (a typed report,
:mod:`formation.reports`) before it exits on the launcher's STOP. Either can
be started by hand (``formation plant ...``, ``formation agent ...``) on
another machine. A process whose launcher disappears (its liveliness token
goes) stops on its own.

Clocks:

* lock-step: the plant owns simulated time. At tick k it hands out the
  readings and waits until every member agent's command for tick k has
  arrived (or its liveliness is gone, or ``deadline_s`` passed: then that agent
  is taken out of the roster, counted, and its robot's firmware takes over
  after ``firmware.timeout_s``). A reading is sent again every
  ``plant_node.RESEND_S`` while its command is missing, so a process that lost its link
  for a moment catches up. An agent runs tick k once it holds the shares of
  the previous protocol tick from every neighbour that was a member then.
  Scheduled process faults happen at their tick: the plant asks the launcher
  to kill, restart, stop or continue the agent's process and waits for the
  answer, so the run equals the in-process run bit for bit.
* real time: the plant paces ticks by the wall clock and never waits; an
  agent answers the newest reading it has.

Threads (lock-step): commands, readings and shares are taken on Zenoh's own
network thread (direct callbacks: no hand-over to a Python thread per
message). The plant's tick loop is woken once per tick, by the command that
completes it. An agent runs its tick on the network thread that brought the
reading, unless it must wait (before START, or for late shares at a protocol
tick): then its main thread takes it, so Zenoh's thread never blocks.

``FORMATION_TRACE=FOLDER`` makes each process record per-tick timestamps
(:class:`formation.trace.TickTrace`); ``benchmarks/trace_ticks.py FOLDER`` shows where a
tick's time goes (docs/speed.md).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import AliveWatcher, Token, declare_alive
from bus.messages import Control, ControlKind, RunBounds, Telemetry, control_parts, encode
from bus.session import BusConfig, open_session, publisher, wait_matched
from formation.scenario import Scenario

log = logging.getLogger("formation.nodes")

# A launcher unseen this long is gone. Not at once: a process stopped (SIGSTOP) for longer
# than the link lease loses every link, sees every token vanish, and reconnects on SIGCONT.
LAUNCHER_GRACE_S = 3.0


@dataclass
class NodeOptions:
    """How a plant or agent process runs: its run, bus, seed and clock (from its flags)."""

    run_id: str
    bus: BusConfig
    seed: int
    clock: str = "lockstep"
    record: bool = False  # publish telemetry for a recorder
    incarnation: int = 0  # agents: which life (a restarted agent's is > 0)
    joined_tick: int = 0  # agents: the tick it (re)joins at; > 0 means no START to wait for
    peers: tuple[int, ...] | None = None  # agents rejoining: the members to see before READY
    journal: Path | None = None  # agents: append every protocol sample here (survives SIGKILL)


class Node:
    """What both processes share: the session, control traffic, liveliness, the launcher."""

    def __init__(self, scenario: Scenario, opts: NodeOptions, role: str, sender: str | int):
        self.scenario = scenario
        self.opts = opts
        self.run = opts.run_id
        self.role = role
        self.sender = sender
        self.bounds = RunBounds(scenario.n_agents, scenario.ticks)
        self.session = open_session(opts.bus)
        self.control_in: Fifo[Control] = Fifo()
        self.subscriptions: list[Subscription] = []
        self.subscribe(keys.control(self.run, keys.LAUNCHER), self.control_in.sink)
        self.control_pub = publisher(self.session, keys.control(self.run, sender))
        self.telemetry_pub = None
        if opts.record:
            # Reliable for lock-step: the recording must hold every sample.
            self.telemetry_pub = publisher(
                self.session, keys.telemetry(self.run, sender), reliable=opts.clock == "lockstep"
            )
        self.on_alive: list = []  # called (on Zenoh's thread) when someone joins or leaves
        self._launcher_seen = False
        self._launcher_missing_since: float | None = None
        self.watcher = AliveWatcher(self.session, self.run, on_event=self._alive_event)
        self.token: Token | None = None  # declared by ready()

    def _alive_event(self, event) -> None:
        if event.role == keys.LAUNCHER:
            if event.joined:
                self._launcher_seen = True
                self._launcher_missing_since = None
            else:
                self._launcher_missing_since = time.monotonic()
        for f in self.on_alive:
            f(event)

    def launcher_lost(self) -> bool:
        """The launcher was seen and has been gone for ``LAUNCHER_GRACE_S``."""
        since = self._launcher_missing_since
        return (
            self._launcher_seen
            and since is not None
            and time.monotonic() - since > LAUNCHER_GRACE_S
        )

    def subscribe(self, key: str, sink, **kw) -> Subscription:
        sub = Subscription(self.session, key, sink, bounds=self.bounds, **kw)
        self.subscriptions.append(sub)
        return sub

    def receive_stats(self) -> dict[str, dict]:
        return {s.name: s.snapshot() for s in self.subscriptions}

    def publish_telemetry(self, msg: Telemetry) -> None:
        if self.telemetry_pub is not None:
            self.telemetry_pub.put(encode(msg))

    def control(self, kind: ControlKind, tick: int = 0, text: str = "") -> None:
        self.control_pub.put(encode(Control(kind, keys.control_sender_id(self.sender), tick, text)))

    def ready(self, timeout: float) -> None:
        """Declare liveliness, wait to be heard by the launcher, say READY."""
        self.token = declare_alive(self.session, self.run, self.role)
        if not wait_matched(self.control_pub, timeout):
            raise NodeError(
                f"{self.role}: nobody listens on the run's control key after {timeout:g} s"
            )
        self.control(ControlKind.READY, self.opts.incarnation)

    def wait_control(self, kind: ControlKind, timeout: float | None) -> Control | None:
        return self.control_in.wait_for(lambda c: c.kind == kind, timeout)

    def done(self, report_json: str, timeout: float) -> None:
        """Report, then stay until the launcher says "exit" (a close does not flush)."""
        for part in control_parts(ControlKind.DONE, 0, report_json):  # a large run's is long
            self.control(ControlKind.DONE, part.tick, part.text)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.launcher_lost():
            if self.control_in.wait_for(lambda c: c.kind == ControlKind.STOP and c.text == "exit",
                                        0.5) is not None:  # fmt: skip
                return

    def close(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.watcher.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


class NodeError(RuntimeError):
    """A process that cannot go on; the message says why in one line."""
