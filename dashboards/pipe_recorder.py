"""Recording an in-process run on the other core: a recorder child fed through a pipe.

Rerun's batching and encoding cost CPU; inside the simulation's process
they share its core and its GIL (a recorded run cost 1.4x an unrecorded
one). :class:`PipeRecorder` is a telemetry sink (``sink(msg) -> None``, what
``formation.inprocess.run_inprocess(..., telemetry=sink)`` calls) that only
encodes the batch (:func:`bus.messages.encode`, a few array copies) and queues
it; a feeder thread, woken every WAKE_BATCHES batches or WAKE_S seconds,
writes them to the stdin of ``python -m dashboards.pipe_recorder``, which runs
the :class:`dashboards.recorder.Recorder`, on one core while the run goes on.
The simulation's process never imports Rerun.

Frames on the pipe: a 4-byte little-endian length, then the payload; the
first frame is a JSON header (path, run id, :class:`dashboards.runinfo.RunInfo`,
scenario text, viewer wish, the run's last tick), the others encoded
telemetry. End of the pipe means "finish": the child logs what it has, writes
the file's footer, prints a :class:`dashboards.recording.RecorderReport` line,
closes its stdout and exits (the parent reads the report to the end of that
pipe; a thread reaps the child, whose teardown takes 5-10 ms more). So
every way the parent ends (return, exception, SIGINT, SIGTERM, even
SIGKILL) leaves a finalised file. The child runs in a process group of its own and
ignores SIGINT (the parent owns a terminal's Ctrl-C and closes the pipe); SIGTERM sent
to the child itself finalises what it received.

Started early: importing Rerun takes the child 0.6-0.8 s of CPU, longer than a short
run. :class:`RecorderChild` starts it before the caller knows the recording (``formation
run`` does so first thing, while it imports and loads the scenario), and a
:class:`PipeRecorder` given it (``child=``) hands it the header. A child no recorder
took is killed and reaped by ``RecorderChild.close()`` (it has written nothing); one whose
pipe ends before a header (its parent died) exits quietly with 0.

Without a viewer the child coalesces by rows only (``coalesce_s=None``: up to
``max_rows`` a stream, or the run's end): a file has nobody to show a batch to at once,
and each ``send_columns`` costs the child about 0.3-0.5 ms of CPU whatever its rows (the
90 s paper run fed over 7 s: 711 calls and 0.70 s of CPU after the import, against 2137
calls and 1.05 s with 0.2 s of wall time). Coalescing never changes what is recorded
(:class:`dashboards.recorder.Recorder`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import selectors
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import IO, Any, BinaryIO

from bus.messages import MessageError, Telemetry, decode, encode
from dashboards.recording import RecorderReport
from dashboards.rrd import check_writable
from dashboards.runinfo import RunInfo, scenario_text
from dashboards.signals import install_signal_handlers

_LENGTH = struct.Struct("<I")
# The feeder wakes once this many batches wait, or WAKE_S after it last woke: one write of
# many frames, 20x fewer wake-ups than one a batch (a viewer still sees a batch within
# WAKE_S of its making).
WAKE_BATCHES = 32
WAKE_S = 0.05
SETTLE_S = 0.1  # the child's blueprint, once the layout has not changed for this long
ROOT = Path(__file__).resolve().parent.parent  # the project, importable by the child


class RecorderChild:
    """``python -m dashboards.pipe_recorder`` started now, its header to come (see the module
    docstring): it imports Rerun while the caller goes on, on one core (the last this process
    may use). :class:`PipeRecorder` takes it (``child=``); ``close()`` kills and reaps a child
    no recorder took (idempotent; nothing once taken: the recorder closes it).
    """

    def __init__(self, python: str = sys.executable) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
        # No BLAS thread pool: the child does no linear algebra, and starting one costs it
        # 50 ms of CPU (numpy's import: 0.16 s against 0.10 s).
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        read_end, self.fd = os.pipe()
        _widen(self.fd)
        try:
            self.proc = subprocess.Popen(
                [python, "-m", "dashboards.pipe_recorder"],
                stdin=read_end,
                stdout=subprocess.PIPE,  # the report line; stderr is the caller's
                env=env,
                process_group=0,  # a terminal's Ctrl-C is the parent's: it closes the pipe
            )
        except BaseException:
            os.close(self.fd)
            raise
        finally:
            os.close(read_end)
        self.pinned = _one_core(self.proc.pid)
        self.taken = False

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self) -> None:
        """Stop a child that no recorder took: killed (it has opened no file) and reaped."""
        if self.taken:
            return
        self.taken = True
        os.close(self.fd)
        self.proc.kill()
        self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def __enter__(self) -> RecorderChild:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PipeRecorder:
    """A telemetry sink whose recording runs in a child process (see the module docstring).

    ``child``: a :class:`RecorderChild` started earlier (default: one started now).
    ``coalesce_s``: None (default) coalesces by rows only without a viewer, 0.2 s with
    one (see :class:`dashboards.recorder.Recorder`).
    ``close()`` (idempotent) ends the pipe, waits up to ``timeout`` s for the
    child to finalise the file, and returns its report (None if it died or
    never started: :func:`dashboards.recording.recording_summary` then
    inspects the file).
    """

    def __init__(
        self,
        path: str | Path,
        scenario: Any,
        run_id: str,
        *,
        view: bool = False,
        coalesce_s: float | None = None,
        python: str = sys.executable,
        child: RecorderChild | None = None,
    ) -> None:
        self.path = check_writable(path)  # before the run: a bad path is one line, not a death
        if coalesce_s is None and view:
            coalesce_s = 0.2  # a viewer shows each batch within 0.2 s of its making
        self.run_id = run_id
        self.exit_code: int | None = None
        self.dropped = 0  # batches the child could not take (it died)
        self.cpu_s = 0.0  # CPU this process spent on recording (queueing, encoding, writing)
        self.report: RecorderReport | None = None
        self._end_tick = scenario.ticks - 1
        header = {
            "path": str(self.path.absolute()),  # the caller's directory, not the child's
            "run_id": run_id,
            "view": view,
            "coalesce_s": coalesce_s,  # None: by rows only
            "end_tick": self._end_tick,  # the plant's world row of this tick ends the run
            "info": RunInfo.from_scenario(scenario, run_id).to_dict(),
            "scenario_text": scenario_text(scenario),
        }
        if child is None or child.taken:
            child = RecorderChild(python)
        child.taken = True  # this recorder's from now on: close() ends its pipe
        self._proc, self._w = child.proc, child.fd
        self._pinned = child.pinned and not view
        if child.pinned and view:  # a viewer the child spawns would inherit the one core
            _all_cores(self._proc.pid)
        payload = json.dumps(header).encode()
        self._header = _LENGTH.pack(len(payload)) + payload
        self._queue: deque[bytes] = deque([self._header])  # frames: length, then payload
        self._cond = threading.Condition()
        self._closing = False
        self._closed = False
        self._wake = False  # the sink's call to write now (WAKE_BATCHES waiting, the run's end)
        self._feeder = threading.Thread(target=self._feed, name="pipe-recorder", daemon=True)
        self._feeder.start()

    def __call__(self, msg: Telemetry) -> None:
        """Queue one batch, encoded (never blocks, never raises); wake the feeder once
        WAKE_BATCHES wait, or at the run's end."""
        t0 = time.thread_time()
        try:
            payload = encode(msg)
        except Exception:  # noqa: BLE001 - a batch that cannot be sent is counted, not raised
            self.dropped += 1
        else:
            # A deque: appended here, taken by the feeder, without a lock. Encoded here, in the
            # thread that has the GIL anyway: the feeder only writes (os.write releases it), so
            # it never waits for the GIL behind the simulation (5 ms a hand-over).
            self._queue.append(_LENGTH.pack(len(payload)) + payload)
            if self._ends_run(msg):
                self._wake_feeder()
                time.sleep(0)  # the GIL to the feeder now: the child gets the end at once
            elif len(self._queue) >= WAKE_BATCHES:
                self._wake_feeder()
        self.cpu_s += time.thread_time() - t0

    def _wake_feeder(self) -> None:
        with self._cond:
            self._wake = True
            self._cond.notify()

    on_telemetry = __call__

    def _ends_run(self, msg: Telemetry) -> bool:
        """The plant's world row of the last tick: sent at once, the child logs what it holds
        while the run assembles its result (see :class:`dashboards.recorder.Recorder`)."""
        return (msg.stream == "world" and msg.source == "plant" and len(msg.ticks) > 0
                and msg.ticks[-1] >= self._end_tick)  # fmt: skip

    @property
    def pid(self) -> int:
        """The recorder child's process id."""
        return self._proc.pid

    def _feed(self) -> None:
        try:
            self._feed_until_closed()
        finally:
            self.cpu_s += time.thread_time()  # this thread's CPU, all of it recording's

    def _feed_until_closed(self) -> None:
        alive = True
        queue = self._queue
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._wake or self._closing, WAKE_S)
                self._wake = False
                done = self._closing
            frames = [queue.popleft() for _ in range(len(queue))]
            if alive and frames:
                alive = _write_all(self._w, b"".join(frames))
            if not alive:  # the header's frame is not a batch
                self.dropped += len(frames) - (1 if frames and frames[0] is self._header else 0)
            if done:
                return

    def close(self, timeout: float = 120.0) -> RecorderReport | None:
        """End the pipe, wait for the child to finalise the file; its report (or None)."""
        if self._closed:
            return self.report
        self._closed = True
        try:
            with self._cond:
                self._closing = True
                self._cond.notify()
            self._feeder.join()
        finally:
            os.close(self._w)  # end of pipe: the child finalises (also if we are interrupted)
        proc = self._proc
        if self._pinned:
            _all_cores(proc.pid)
        out = _read_to_end(proc.stdout, timeout) if proc.stdout is not None else b""
        if out is None:  # no end within the timeout
            proc.kill()
            out, _ = proc.communicate()
        elif proc.stdout is not None:
            proc.stdout.close()
        self.report = RecorderReport.from_output(out.decode(errors="replace").splitlines())
        code = proc.poll()
        if code is None and self.report is not None:
            # The report is its last word: it closed its stdout and exits with 0 (child_main
            # returned 0 to print it); its teardown (Rerun's memory unmapped) takes 5-10 ms
            # more, which nothing here waits for: a thread reaps it.
            code = 0
            threading.Thread(target=self._reap, name="pipe-recorder-reap", daemon=True).start()
        elif code is None:  # it died, or is dying, without a report: its status says how
            code = proc.wait()
        self.exit_code = code
        return self.report

    def _reap(self) -> None:
        self.exit_code = self._proc.wait()


def _one_core(pid: int) -> bool:
    """Keep the recorder child on one core, the last this process may use, while the run
    goes on (Linux; nothing with a single core): its threads (Python's, Rerun's batcher and
    file writer, started after this and inheriting it) at times took both cores of a 2-core
    machine, and the simulation waited for one (26-57 ms of a 1 s run; 7-10 ms so). True if
    it was pinned."""
    with contextlib.suppress(AttributeError, OSError):
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(pid, {cpus[-1]})
            return True
    return False


def _all_cores(pid: int) -> None:
    """Every thread of the child back on the cores this process may use: the run is over,
    its last batches and the file's footer may take them all."""
    with contextlib.suppress(AttributeError, OSError):
        cpus = os.sched_getaffinity(0)
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(int(tid), cpus)


def _widen(fd: int, size: int = 1 << 20) -> None:
    """Grow the pipe's buffer (Linux; 1 MB is the default limit): while the child starts
    (imports Rerun), batches wait in the kernel, not in this process, and so survive its
    death."""
    with contextlib.suppress(AttributeError, OSError):
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, size)


def _read_to_end(stream: IO[bytes], timeout: float) -> bytes | None:
    """Everything until the end of ``stream`` (a pipe), or None after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    fd, chunks = stream.fileno(), list[bytes]()
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                return None
            data = os.read(fd, 1 << 16)
            if not data:
                return b"".join(chunks)
            chunks.append(data)


def _write_all(fd: int, data: bytes) -> bool:
    """Write everything; False once the reader is gone."""
    view = memoryview(data)
    try:
        while view:
            view = view[os.write(fd, view) :]
    except (BrokenPipeError, OSError):
        return False
    return True


def _read_frame(stream: BinaryIO) -> bytes | None:
    head = stream.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        return None  # end of pipe
    (n,) = _LENGTH.unpack(head)
    body = stream.read(n)
    return body if len(body) == n else None


def child_main(stream: BinaryIO) -> int:
    """The child: record the frames on ``stream`` until its end; print the report line."""
    from dashboards.recorder import Recorder  # Rerun: here, in the child only

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent owns Ctrl-C, and closes the pipe
    first = _read_frame(stream)
    if first is None:  # started early, and the parent ended (or recorded nothing) before
        return 0
    header = json.loads(first)
    coalesce = header.get("coalesce_s", 0.2)
    try:
        recorder = Recorder(
            header["path"],
            RunInfo.from_dict(header["info"]),
            header["run_id"],
            view=bool(header.get("view")),
            scenario_text=header.get("scenario_text", ""),
            coalesce_s=math.inf if coalesce is None else float(coalesce),
            end_tick=header.get("end_tick"),
            settle_s=SETTLE_S,  # a file only: one blueprint, not one a layout change
        )
    except Exception as exc:  # noqa: BLE001 - one line; the run's summary reports the death
        print(f"formation: cannot record to {header['path']}: {exc}", file=sys.stderr)
        return 2
    install_signal_handlers(recorder.close)  # SIGTERM: SystemExit -> finally -> close
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # ... but still not SIGINT
    malformed = 0
    stopped_by = "end of pipe"
    try:
        while (frame := _read_frame(stream)) is not None:
            try:
                msg = decode(frame)
            except MessageError:
                malformed += 1
                continue
            if isinstance(msg, Telemetry):
                recorder.on_telemetry(msg)
            else:
                malformed += 1
    except SystemExit:
        stopped_by = "signal SIGTERM"  # as the recorder process says it
    finally:
        recorder.close()
    report = RecorderReport.of(recorder, header["run_id"], header["path"], stopped_by,
                               malformed=malformed)  # fmt: skip
    with contextlib.suppress(BrokenPipeError):  # the parent is gone (killed): the file stays
        print(report.to_json(), flush=True)
    return 0


if __name__ == "__main__":
    from dashboards.rrd import decline_pandas

    decline_pandas()
    code = child_main(sys.stdin.buffer)
    # The file is finalised and the report printed: the interpreter's teardown (Rerun's
    # exit hooks, its threads) would cost the waiting parent another 0.09 s for nothing.
    sys.stdout.flush()
    sys.stderr.flush()
    os.close(1)  # the parent reads the report to the end of this pipe: now, not after the exit
    os._exit(code)
