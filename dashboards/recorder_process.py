"""The recorder of a distributed run: a process that subscribes to the run's telemetry.

``formation record SCENARIO --run-id ID --out PATH.rrd`` (or ``python -m
dashboards.recorder_process ...``) declares liveliness role ``recorder``,
subscribes to ``formation/<run>/telemetry/*`` (the Zenoh callback only
decodes and enqueues; a worker thread logs, :class:`BusRecorder`), prints
``READY recorder <run>`` and records until one of its exit paths, each of
which finalises the file (footer written) and prints a
:class:`dashboards.recording.RecorderReport` as one JSON line:

* the launcher's STOP on ``control/launcher`` (with the launcher's sender
  id; ``"finish"`` then waits up to ``--finish-timeout-s`` for ``"exit"``,
  while the agents send their last batches). A Control on ``control/recorder``,
  or one whose sender id is not the launcher's, never stops it: counted in
  ``control_ignored``;
* SIGTERM or SIGINT;
* the launcher gone: once its liveliness token (role ``launcher``) has been
  seen, its disappearance (exit, crash, SIGKILL) for ``LAUNCHER_GRACE_S`` ends the
  recording. Not at once: a recorder whose Zenoh threads starve past the link lease (four
  processes starting on two cores, TLS handshakes) loses its links, sees every token vanish
  and relinks; it once ended there, before the run, with an empty recording.

SIGKILL cannot be caught: the file then lacks its footer, and
:func:`dashboards.recording.recording_summary` reports what it holds.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bus import keys
from bus.endpoint import Fifo, MismatchError, Subscription
from bus.liveliness import AliveEvent, AliveWatcher, declare_alive
from bus.messages import Control, ControlKind, Telemetry, decode
from bus.security import CredentialsError
from bus.session import BusConfig, BusConfigError, open_session
from bus.topology import process_config, run_of
from dashboards.recording import RecorderReport
from dashboards.rrd import RecordingPathError, check_writable
from dashboards.signals import install_signal_handlers, restore_signal_handlers
from formation.flags import UsageError, add_scenario_args, scenario_from_args
from formation.nodes import LAUNCHER_GRACE_S
from formation.scenario import ScenarioError

if TYPE_CHECKING:
    from dashboards.recorder import Recorder

log = logging.getLogger("dashboards.recorder_process")

LAUNCHER_SENDER = keys.control_sender_id(keys.LAUNCHER)


def _check_telemetry(_info: keys.KeyInfo, msg: object) -> None:
    if not isinstance(msg, Telemetry):
        raise MismatchError(f"{type(msg).__name__} on the telemetry channel")


class BusRecorder:
    """Feeds a :class:`Recorder` from a run's telemetry keys.

    The Zenoh callback only decodes and enqueues (a slow callback stalls
    the whole session); a worker thread logs. Malformed payloads and
    non-telemetry messages are counted (``stats()["subscription"]``) and
    logged by :class:`bus.endpoint.Subscription`, never raised.
    """

    def __init__(self, session: Any, run_id: str, recorder: Recorder) -> None:
        self.recorder = recorder
        self.run_id = run_id
        self._fifo: Fifo[Telemetry] = Fifo()
        self._last_arrival = time.monotonic()
        self._sub = Subscription(
            session,
            keys.any_telemetry(run_id),
            self._sink,
            decoder=decode,
            check=_check_telemetry,
            name="recorder",
        )
        self._worker = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self._worker.start()

    def _sink(self, _sender: keys.Id, msg: Telemetry) -> None:
        self._last_arrival = time.monotonic()
        self._fifo.put(msg)

    def _drain(self) -> None:
        while True:
            msg = self._fifo.get(timeout=None)
            if msg is None:  # closed and empty
                return
            self.recorder.on_telemetry(msg)

    def wait_quiet(self, quiet_s: float = 0.3, timeout: float = 5.0) -> bool:
        """Wait until nothing arrived for ``quiet_s`` and the queue is empty."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:  # silence has no event to wait on: poll
            idle = time.monotonic() - self._last_arrival
            if idle >= quiet_s and len(self._fifo) == 0:
                return True
            time.sleep(min(0.05, max(0.0, quiet_s - idle) + 0.01))
        return False

    def stats(self) -> dict[str, Any]:
        return {"subscription": self._sub.snapshot(), "queued": len(self._fifo)}

    def close(self) -> None:
        """Stop receiving, log what is queued (the recorder stays open)."""
        self._sub.close()
        self._fifo.close()
        self._worker.join(timeout=30)


class StopWatch:
    """Why the recorder should stop: the launcher's STOP, a signal, or the launcher gone.

    Thread-safe: Zenoh threads and the signal handler report here, the main
    thread waits in :meth:`wait`.
    """

    def __init__(
        self,
        finish_timeout_s: float,
        on_launcher_seen: Callable[[], None] | None = None,
        grace_s: float = LAUNCHER_GRACE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.finish_timeout_s = finish_timeout_s
        self._on_launcher_seen = on_launcher_seen
        self.grace_s = grace_s  # the launcher is gone once missing this long
        self._clock = clock
        self.reason: str | None = None
        self.ignored = 0  # Control messages that may not stop the recorder
        self._finishing_since: float | None = None
        self._launcher_seen = False
        self._launcher_missing_since: float | None = None
        self._cond = threading.Condition()

    def _stop(self, reason: str) -> None:
        with self._cond:
            if self.reason is None:
                self.reason = reason
            self._cond.notify_all()

    def on_launcher_control(self, _sender: keys.Id, msg: Control) -> None:
        """A Control on ``control/launcher`` whose sender id is the launcher's (checked)."""
        if msg.kind != ControlKind.STOP:
            return
        if msg.text == "finish":  # the plant is done; the agents still flush: wait for "exit"
            with self._cond:
                if self._finishing_since is None:
                    self._finishing_since = self._clock()
                self._cond.notify_all()
            return
        self._stop(f"STOP from launcher at tick {msg.tick}: {msg.text}".strip(": "))

    def on_other_control(self, _sender: keys.Id, _msg: Control) -> None:
        """A Control on ``control/recorder``: nobody may steer the recorder there."""
        with self._cond:
            self.ignored += 1

    def on_alive(self, event: AliveEvent) -> None:
        if event.role != keys.LAUNCHER:
            return
        with self._cond:
            if event.joined:
                first, self._launcher_seen = not self._launcher_seen, True
                self._launcher_missing_since = None
            elif self._launcher_seen and self._launcher_missing_since is None:
                first, self._launcher_missing_since = False, self._clock()
            else:
                return
            self._cond.notify_all()
        if first and self._on_launcher_seen is not None:
            self._on_launcher_seen()

    def check(self) -> str | None:
        """The reason to stop now, if any: a STOP, a signal, the launcher missing for
        ``grace_s``, or no "exit" within ``finish_timeout_s`` of "finish"."""
        with self._cond:
            now = self._clock()
            since = self._launcher_missing_since
            if self.reason is None and since is not None and now - since >= self.grace_s:
                self.reason = "launcher gone"
            finishing = self._finishing_since
            if self.reason is None and finishing is not None:
                if now - finishing >= self.finish_timeout_s:
                    self.reason = f'no STOP "exit" within {self.finish_timeout_s:g} s of "finish"'
            return self.reason

    def on_signal(self, signum: int) -> None:
        self._stop(f"signal {signal.Signals(signum).name}")

    def wait(self) -> str:
        """Block until a reason to stop; returns it."""
        while True:
            reason = self.check()
            if reason is not None:
                return reason
            with self._cond:  # bounded: a signal, a grace or a timeout is acted on in time
                counting = (self._launcher_missing_since, self._finishing_since) != (None, None)
                self._cond.wait(0.1 if counting else 1.0)


def run_recorder_process(
    scenario: Any,
    run_id: str,
    out: str | Path,
    *,
    view: bool = False,
    bus_config: BusConfig | None = None,
    quiet_s: float = 0.3,
    finish_timeout_s: float = 10.0,
    ready: Callable[[str], None] = print,
) -> RecorderReport:
    """Record ``run_id`` until an exit path of the module docstring; the file is finalised.

    ``ready`` is called with ``READY recorder <run>`` once subscribed, and
    with ``ALIVE launcher`` when the launcher's liveliness token is first seen
    (from then on, its disappearance ends the recording).
    """
    from dashboards.recorder import Recorder  # imports Rerun (~1 s): not for `formation --help`

    cfg = bus_config or BusConfig.resolve(getattr(scenario, "bus", None))
    watch = StopWatch(finish_timeout_s, on_launcher_seen=lambda: ready("ALIVE launcher"))
    recorder = Recorder.for_scenario(out, scenario, run_id, view=view)
    previous = install_signal_handlers(recorder.close, on_signal=watch.on_signal)
    t0 = time.monotonic()
    bus_stats: dict[str, Any] = {"subscription": {"rejected": 0}}
    rejected_control = 0
    try:
        with open_session(cfg) as session:
            token = declare_alive(session, run_id, keys.RECORDER)
            launcher = Subscription(
                session, keys.control(run_id, keys.LAUNCHER), watch.on_launcher_control
            )
            others = Subscription(
                session, keys.control(run_id, keys.RECORDER), watch.on_other_control
            )
            alive = AliveWatcher(session, run_id, on_event=watch.on_alive)
            bus = BusRecorder(session, run_id, recorder)
            try:
                ready(f"READY recorder {run_id}")
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                watch.wait()
                bus.wait_quiet(quiet_s)
            finally:
                for closing in (alive, launcher, others):
                    closing.close()
                bus.close()
                bus_stats = bus.stats()
                # a Control on control/launcher with another sender id: rejected by the check
                rejected_control = launcher.snapshot()["rejected"] + others.snapshot()["rejected"]
                token.undeclare()
    finally:
        recorder.close()
        restore_signal_handlers(recorder.close, previous)
    return RecorderReport.of(
        recorder, run_id, out, watch.reason or "error",
        malformed=bus_stats["subscription"]["rejected"],
        control_ignored=watch.ignored + rejected_control,
        wall_s=round(time.monotonic() - t0, 3),
    )  # fmt: skip


# -- the command line ------------------------------------------------------------------------
def add_record_parser(subparsers: Any) -> argparse.ArgumentParser:
    """``formation record SCENARIO [scenario flags] --run-id ID --out PATH.rrd [--view]``: the
    scenario flags of ``formation plant`` and ``agent`` (:func:`formation.flags.add_scenario_args`)."""
    p = subparsers.add_parser(
        "record",
        help="record a distributed run's telemetry to a .rrd file until STOP or SIGTERM",
        description=(
            "Subscribe to formation/<run>/telemetry/*, log it to Rerun, and stop on the "
            "launcher's STOP (formation/<run>/control/launcher), SIGTERM/SIGINT, or the "
            "launcher's liveliness token disappearing; then print the counts as one JSON "
            "line. Prints 'READY recorder <run>' once subscribed."
        ),
    )
    add_scenario_args(p)  # the plant's and the agents' own: a run's every process takes them
    p.add_argument("--run-id", default=None,
                   help="the run to record (bus key namespace; default: the credentials' run)")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    p.add_argument("--view", action="store_true", help="also stream to a Rerun viewer if possible")
    p.add_argument("--connect", default=None, help="peer mode: the hub endpoint to connect to")
    p.add_argument("--router", default=None, help="client mode through this Zenoh router")
    p.add_argument("--listen", default=None, help="peer mode: be the hub, listening here")
    p.add_argument("--credentials", type=Path, default=None,
                   help="secure mode: the run's credentials folder (role recorder)")  # fmt: skip
    p.add_argument("--quiet-s", type=float, default=0.3, help="drain until this long silent")
    p.add_argument(
        "--finish-timeout-s", type=float, default=10.0,
        help='after the launcher\'s STOP "finish", wait this long at most for its STOP "exit"',
    )  # fmt: skip
    return p


def _bus_config(args: argparse.Namespace, scenario: Any) -> BusConfig:
    """As the plant's and the agents' (the same flags, the scenario's [bus] tuning)."""
    creds = str(args.credentials) if args.credentials is not None else None
    return process_config(args.connect, args.router, args.listen, scenario.bus, creds,
                          "recorder", run_id=args.run_id)  # fmt: skip


_SAY = threading.Lock()


def _say(line: str) -> None:
    """One whole line on stdout: the watcher's thread and the main thread both speak."""
    with _SAY:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def cmd_record(args: argparse.Namespace) -> int:
    """Run the recorder process; prints READY, then the report line. Exit 0 if all logged."""
    try:
        scenario = scenario_from_args(args)  # as the plant and the agents build it
        check_writable(args.out)
        if args.run_id is not None:
            keys.check_run(args.run_id)
        BusConfig.from_env()  # every FORMATION_ZENOH_* variable checked, as formation record
        bus_config = _bus_config(args, scenario)
        run_id = run_of(args.run_id, bus_config)  # --run-id, else the credentials'
    except (ScenarioError, UsageError, RecordingPathError, BusConfigError, CredentialsError,
            keys.BusKeyError) as exc:  # fmt: skip
        print(f"formation record: {exc}", file=sys.stderr)
        return 2
    report = run_recorder_process(
        scenario, run_id, args.out, view=args.view, bus_config=bus_config,
        quiet_s=args.quiet_s, finish_timeout_s=args.finish_timeout_s,
        ready=_say,
    )  # fmt: skip
    print(report.to_json(), flush=True)
    return 0 if report.errors == 0 else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m dashboards.recorder_process SCENARIO --run-id ID --out PATH.rrd ...``."""
    parser = argparse.ArgumentParser(prog="formation")
    sub = parser.add_subparsers(dest="command", required=True)
    add_record_parser(sub)
    args = parser.parse_args(["record", *(sys.argv[1:] if argv is None else argv)])
    return cmd_record(args)


if __name__ == "__main__":
    from dashboards.rrd import decline_pandas

    decline_pandas()
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    sys.exit(main())
