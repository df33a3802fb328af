"""What the two kinds of process of a distributed run share: the world plant
(:mod:`formation.plant_node`) and one robot agent (:mod:`formation.agent_node`).

Each opens one Zenoh session (a :class:`Node`), declares its subscribers and a liveliness
token, says READY on its control key, waits for START, runs the one tick loop
(:mod:`formation.loop`) and reports DONE (a typed report,
:mod:`formation.reports`) before it exits on the launcher's STOP. Either can
be started by hand (``formation plant ...``, ``formation agent ...``) on
another machine. Its READY carries the fingerprint of the scenario it resolved
(:func:`ready_text`: a hash of its canonical form, with the seed): the launcher refuses
to start a run whose processes would run different scenarios, naming who and what differs.

Every wait of a process (for START, for the answer to a process fault, for the launcher's
"exit") also ends when the launcher disappears (its liveliness token gone for
``LAUNCHER_GRACE_S``) or stops the run: such a process stops on its own. The launcher's STOP
"interrupted" (its Ctrl-C), or a SIGINT of the process's own (a terminal's Ctrl-C reaches
the whole process group), ends the ticks where they are: the plant then reports the ticks
it ran (the launcher's partial summary), an agent its samples so far. A STOP "failed: ..."
(the launcher refused or could not go on) ends the process with that reason.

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
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from bus import keys
from bus.endpoint import Fifo, Subscription
from bus.liveliness import AliveWatcher, Token, declare_alive
from bus.messages import (
    Control,
    ControlKind,
    RunBounds,
    Telemetry,
    control_parts,
    encode,
)
from bus.session import BusConfig, open_session, publisher, wait_matched
from formation.same_scenario import ready_text
from formation.scenario import Scenario

log = logging.getLogger("formation.nodes")

# A launcher unseen this long is gone. Not at once: a process stopped (SIGSTOP) for longer
# than the link lease loses every link, sees every token vanish, and reconnects on SIGCONT.
LAUNCHER_GRACE_S = 3.0

# The launcher's STOP texts: "finish" (the plant is done: agents report), "exit" (reports
# taken: exit now), "interrupted" (Ctrl-C: report the ticks run), "failed: <why>" (the launcher
# refused the run or cannot go on: exit).
STOP_FINISH, STOP_EXIT, STOP_INTERRUPTED, STOP_FAILED = "finish", "exit", "interrupted", "failed"
SLICE_S = 0.25  # a wait that must also notice a lost launcher or a STOP looks this often


def patient_sigint(on_first: Callable[[], None] | None = None,
                   window_s: float = 1.0) -> Callable[[], None]:  # fmt: skip
    """A SIGINT handler for a process that winds down after a Ctrl-C; returns the undo. The
    first SIGINT calls ``on_first`` (None: it came already, now). One within ``window_s`` of
    the first is the same Ctrl-C (``timeout -s INT`` signals the process, then its group);
    a later one raises KeyboardInterrupt: stop now. Main thread only (else nothing); an
    ignored SIGINT stays ignored (a sweep's workers and their runs leave Ctrl-C to the sweep)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is signal.SIG_IGN):  # fmt: skip
        return lambda: None
    first = [] if on_first is not None else [time.monotonic()]

    def handler(_signum: int, _frame: object) -> None:
        if not first:
            first.append(time.monotonic())
            if on_first is not None:
                on_first()
        elif time.monotonic() - first[0] > window_s:
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)

    def restore() -> None:
        signal.signal(signal.SIGINT, previous)

    return restore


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
        # Set by the launcher's first STOP (its text in stop_text) or by a SIGINT (interrupted).
        self.stopping = threading.Event()
        self.stop_text: str | None = None
        self.interrupted = False  # by a SIGINT of this process's own
        self.subscriptions: list[Subscription] = []
        self.subscribe(keys.control(self.run, keys.LAUNCHER), self._on_control)
        self.control_pub = publisher(self.session, keys.control(self.run, sender))
        self.telemetry_pub = None
        if opts.record:
            # Reliable for lock-step: the recording must hold every sample.
            self.telemetry_pub = publisher(
                self.session, keys.telemetry(self.run, sender), reliable=opts.clock == "lockstep"
            )
        self.on_alive: list = []  # called (on Zenoh's thread) when someone joins or leaves
        self.watcher = AliveWatcher(self.session, self.run, on_event=self._alive_event)
        self.token: Token | None = None  # declared by ready()

    def _on_control(self, _sender, msg: Control) -> None:
        if msg.kind == ControlKind.STOP and not self.stopping.is_set():
            self.stop_text = msg.text
            self.stopping.set()
        self.control_in.put(msg)

    def on_sigint(self) -> None:
        """A Ctrl-C: end the ticks as the launcher's STOP "interrupted" does."""
        self.interrupted = True
        if not self.stopping.is_set():
            self.stop_text = STOP_INTERRUPTED
            self.stopping.set()

    def catch_sigint(self) -> Callable[[], None]:
        """Make a SIGINT call :meth:`on_sigint` (a second one, later, raises
        KeyboardInterrupt, as before); returns the undo."""
        return patient_sigint(self.on_sigint)

    @property
    def interrupting(self) -> bool:
        """The run is being interrupted (the launcher's Ctrl-C, or this process's own)."""
        return self.stopping.is_set() and self.stop_text == STOP_INTERRUPTED

    def refusal(self) -> str | None:
        """Why the launcher ended the run, if its STOP said it failed or refused."""
        text = self.stop_text
        if not self.stopping.is_set() or text in (STOP_FINISH, STOP_EXIT, STOP_INTERRUPTED):
            return None
        return text or "stopped without a reason"

    def wait_launcher(self, pred: Callable[[Control], bool], timeout: float,
                      until_stop: bool = True) -> Control | None:  # fmt: skip
        """The first control message satisfying ``pred`` within ``timeout``; None sooner if
        the launcher is lost or (``until_stop``) the run stops."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            msg = self.control_in.wait_for(pred, min(SLICE_S, max(0.0, left)))
            if msg is not None:
                return msg
            if (until_stop and self.stopping.is_set()) or self.launcher_lost() or left <= 0:
                return None

    def wait_start(self, timeout: float) -> str | None:
        """Wait for START; why not (one line), if it did not come."""
        if self.wait_launcher(lambda c: c.kind == ControlKind.START, timeout) is not None:
            return None
        if self.launcher_lost():
            return "the launcher is gone"
        if self.stopping.is_set():
            why = self.refusal()
            return f"the launcher stopped the run before START: {why}" if why else "interrupted"
        return f"no START from the launcher within {timeout:g} s"

    def wait_stop(self, timeout: float) -> bool:
        """Wait for the launcher's STOP; False if it did not come (or the launcher is lost)."""
        deadline = time.monotonic() + timeout
        while not self.stopping.wait(SLICE_S):
            if self.launcher_lost() or time.monotonic() >= deadline:
                return False
        return True

    def _alive_event(self, event) -> None:
        for f in self.on_alive:
            f(event)

    def launcher_lost(self) -> bool:
        """The launcher was seen and has been gone for ``LAUNCHER_GRACE_S``."""
        return self.watcher.gone_for(keys.LAUNCHER) > LAUNCHER_GRACE_S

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
        text = ready_text(self.scenario, self.opts.seed)  # what it runs, for the launcher
        self.control(ControlKind.READY, self.opts.incarnation, text)

    def done(self, report_json: str, timeout: float) -> None:
        """Report, then stay until the launcher says "exit" (a close does not flush)."""
        for part in control_parts(ControlKind.DONE, 0, report_json):  # a large run's is long
            self.control(ControlKind.DONE, part.tick, part.text)
        self.wait_launcher(lambda c: c.kind == ControlKind.STOP and c.text == STOP_EXIT, timeout,
                           until_stop=False)  # fmt: skip

    def close(self) -> None:
        for s in self.subscriptions:
            s.close()
        self.watcher.close()
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


class NodeError(RuntimeError):
    """A process that cannot go on; the message says why in one line."""
