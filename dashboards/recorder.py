"""Telemetry to Rerun: every state, formation error and event of a run, in a .rrd (and a viewer).

:class:`Recorder` takes :class:`bus.messages.Telemetry` batches (the streams
of :mod:`formation.telemetry`), hands them to :class:`dashboards.routes.Router`
(which entity each column goes to), and keeps the books: batches and rows
received per source and stream, duplicates, gaps in the batch numbers,
batches that could not be logged. Every entity of a batch is logged with
one ``send_columns`` call on an explicit :class:`rerun.RecordingStream`
with explicit ``sim_time``/``tick`` index columns (``rr.set_time`` is per
thread, and batches may come from a Zenoh callback thread or a pipe).

Who feeds it: ``formation run --mode inprocess --record`` through a
recorder child process (:mod:`dashboards.pipe_recorder`, so Rerun's
encoding runs on another core), the recorder process of a distributed run
(:mod:`dashboards.recorder_process`), or a test directly.

Known traps (rerun-sdk 0.41), handled here or where named:

* a viewer that is not listening stalls logging: :mod:`dashboards.viewer`;
* a file sink left by SIGKILL lacks its footer: :meth:`Recorder.close`
  writes it, the recorder processes close on every other exit path, and
  :mod:`dashboards.rrd` inspects and repairs a cut file, helped by the
  ``recording/received`` checkpoint this recorder rewrites every
  ``CHECKPOINT_S`` (what it had logged so far).
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from bus.messages import Telemetry
from dashboards import scene
from dashboards.blueprint import Layout, blueprint_for
from dashboards.paths import Paths
from dashboards.routes import Router
from dashboards.runinfo import RunInfo, scenario_text
from dashboards.viewer import VIEWER_PORT, spawn_viewer, viewer_plan

log = logging.getLogger("dashboards.recorder")

CHECKPOINT_S = 0.5  # wall seconds between rewrites of recording/received


@dataclass
class StreamBooks:
    """What arrived on one (source, stream)."""

    batches: int = 0  # distinct batches accepted (a duplicate is not counted again)
    rows: int = 0
    logged_batches: int = 0  # of those, handed to Rerun so far (coalescing holds some)
    logged_rows: int = 0
    seqs: set[int] = field(default_factory=set)
    seen: set[tuple[int, int]] = field(default_factory=set)  # (seq, first tick)
    duplicates: int = 0
    errors: int = 0  # batches that could not be logged (bad shape, routing failure)


class Recorder:
    """Logs telemetry batches of one run to a .rrd file (and a viewer).

    ``path`` None records nothing to disk (only a viewer, if ``view``).
    ``info`` (:class:`dashboards.runinfo.RunInfo`, or None) gives the static
    world and the blueprint; :meth:`for_scenario` builds it from a scenario.
    ``on_telemetry`` is thread-safe and never raises; ``close`` flushes and
    writes the file's footer (idempotent).

    Batching: with ``coalesce_s > 0`` (default 0.2), consecutive batches of a
    stream that arrive within that many wall seconds are logged together (at
    most ``max_rows`` rows): a run faster than real time then makes ~10x fewer,
    larger chunks, while in a real-time run each batch still reaches the
    viewer within ``coalesce_s`` of its arrival (a flusher thread sends what
    waits that long). ``coalesce_s=math.inf``: by rows only (a file nobody watches:
    the chunks then do not follow the wall clock). ``coalesce_s=0``: one call per batch
    and entity. What is recorded is the same either way: the trail, sent whole once per
    batch, gets its row at the end of each batch a coalesced call holds.

    ``settle_s``: with a file only (no viewer to show the layout as it is learned), the
    blueprint is sent once the layout the data tell (the controller's groups, the plant's
    command links) has not changed for ``settle_s``, or at close: one blueprint instead of
    one at the start and one per change (12 ms of the recorder's CPU each). 0: at once.

    ``end_tick``: the run's last tick, when known (a run in process). The plant's
    ``world`` batch of that tick ends the simulation: what is held is logged then, and
    what still comes (the last partial batches) as it comes, so that closing is left with
    the file's footer, not with a batch of every stream (logged while the run assembles
    its result).
    """

    def __init__(
        self,
        path: str | Path | None,
        info: RunInfo | None,
        run_id: str = "",
        view: bool = False,
        application_id: str = "formation",
        *,
        scenario_text: str = "",
        coalesce_s: float = 0.2,
        max_rows: int = 1000,
        end_tick: int | None = None,
        settle_s: float = 0.0,
    ) -> None:
        self.path = Path(path) if path is not None else None
        self.run_id = run_id or (info.run_id if info is not None else "")
        self.info = info
        self.viewing = False
        self.sends = 0  # send_columns calls made
        self._lock = threading.Lock()
        self._closed = False
        self._coalesce_s = float(coalesce_s)
        self._max_rows = int(max_rows)
        self._end_tick = end_tick
        self._held: dict[tuple[str, str], tuple[float, int, list[Telemetry]]] = {}
        self._books: dict[tuple[str, str], StreamBooks] = {}
        self._late = 0
        self._checkpointed: str = ""
        self._rec = self._open_stream(application_id, view)
        self.router = Router(info, self._send, self._static, self._resend_blueprint)
        self._settle_s = float(settle_s) if not self.viewing else 0.0
        self._blueprint: tuple[float, Layout] | None = None  # (due, layout) while it settles
        if self.enabled:
            self._resend_blueprint(Layout())
            name = f"{info.scenario} {info.controller} {self.run_id}" if info else self.run_id
            self._rec.send_recording_name(name)
            scene.log_world(self._static, info, scenario_text)
        self._stop_flusher = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, name="recorder-flush", daemon=True
        )
        self._flusher.start()

    @classmethod
    def for_scenario(
        cls, path: str | Path | None, scenario: Any, run_id: str = "", **kw: Any
    ) -> Recorder:
        """A recorder of a run of ``scenario`` (a :class:`formation.scenario.Scenario`)."""
        info = RunInfo.from_scenario(scenario, run_id)
        return cls(path, info, run_id, scenario_text=scenario_text(scenario), **kw)

    def _open_stream(self, application_id: str, view: bool) -> rr.RecordingStream:
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        sinks: list[Any] = [rr.FileSink(str(self.path))] if self.path is not None else []
        plan, what = viewer_plan() if view else ("off", "")
        if plan == "spawn" and not spawn_viewer():
            plan, what = "none", f"the spawned viewer did not listen on port {VIEWER_PORT}"
        if plan == "none":
            print(f"formation: not viewing live: {what}; recording to {self.path} only",
                  file=sys.stderr)  # fmt: skip
        elif plan in ("spawn", "connect"):
            sinks.append(rr.GrpcSink(what))
            self.viewing = True
        self.enabled = bool(sinks)  # False: counts only (no file, no viewer)
        rec = rr.RecordingStream(
            application_id, recording_id=self.run_id or None, default_enabled=self.enabled
        )
        if self.enabled:
            rec.set_sinks(*sinks)
        return rec

    def _static(self, path: str, archetype: Any) -> None:
        if self.enabled:
            self._rec.log(path, archetype, static=True)

    def _send(
        self, path: str, ix: Sequence[rr.TimeColumnLike], columns: Iterable[rr.ComponentColumn]
    ) -> None:
        self.sends += 1
        if self.enabled:
            self._rec.send_columns(path, indexes=ix, columns=columns)

    def _resend_blueprint(self, layout: Layout) -> None:
        """The data told more about the layout (e.g. the controller's groups): show it (once
        it settled, with ``settle_s``)."""
        if not self.enabled:
            return
        if self._settle_s > 0:
            self._blueprint = (time.monotonic() + self._settle_s, layout)
            return
        self._rec.send_blueprint(
            blueprint_for(self.info, layout), make_active=True, make_default=True
        )

    def _settled_blueprint(self, now: float | None = None) -> None:
        """Send the waiting blueprint if it is due (``now`` None: whenever)."""
        waiting = self._blueprint
        if waiting is not None and (now is None or now >= waiting[0]):
            self._blueprint = None
            self._rec.send_blueprint(
                blueprint_for(self.info, waiting[1]), make_active=True, make_default=True
            )

    # -- telemetry -----------------------------------------------------------------------------
    def on_telemetry(self, msg: Telemetry) -> None:
        """Log one batch (thread-safe; never raises: failures are counted)."""
        with self._lock:
            if self._closed:
                self._late += 1
                return
            key = (msg.source, msg.stream)
            books = self._books.get(key)
            if books is None:
                books = self._books[key] = StreamBooks()
            n = len(msg.ticks)
            sig = (msg.seq, int(msg.ticks[0]) if n else -1)
            if sig in books.seen:
                books.duplicates += 1  # counted, not logged twice (a restarted sender is not one)
                return
            if np.shape(msg.values) != (n, len(msg.columns)) or len(msg.times) != n:
                books.errors += 1
                if books.errors <= 3:
                    log.warning(
                        "recorder: %s/%s seq %d: values %s for %d rows of %d columns",
                        *key, msg.seq, np.shape(msg.values), n, len(msg.columns),
                    )  # fmt: skip
                return
            books.seen.add(sig)
            books.seqs.add(msg.seq)
            self.router.notice(msg)
            books.batches += 1
            books.rows += n
            if self._coalesce_s <= 0 or n == 0:
                self._log(key, [msg])
                return
            self._hold(key, msg)
            if key == ("plant", "world") and self._end_tick is not None:
                if int(msg.ticks[-1]) >= self._end_tick:  # the simulation's last tick
                    self._release_all()
                    self._coalesce_s = 0.0  # from now on, each batch as it comes

    __call__ = on_telemetry

    def _hold(self, key: tuple[str, str], msg: Telemetry) -> None:
        now = time.monotonic()
        held = self._held.get(key)
        if held is not None and held[2][0].columns != msg.columns:
            self._release(key)
            held = None
        first, rows, msgs = held if held is not None else (now, 0, [])
        msgs.append(msg)
        rows += len(msg.ticks)
        if rows >= self._max_rows or now - first >= self._coalesce_s:
            self._held.pop(key, None)
            self._log(key, msgs)
        else:
            self._held[key] = (first, rows, msgs)

    def _log(self, key: tuple[str, str], msgs: list[Telemetry]) -> None:
        books = self._books[key]
        merged = merge(msgs)
        ends = np.cumsum([len(m.ticks) for m in msgs]).tolist() if len(msgs) > 1 else None
        try:
            if len(merged.ticks):
                self.router.route(merged, ends)
        except Exception:  # a malformed batch must never stop the run
            books.errors += len(msgs)
            if books.errors <= 3:
                log.exception("recorder: cannot log %s/%s seq %d", *key, merged.seq)
            return
        books.logged_batches += len(msgs)
        books.logged_rows += len(merged.ticks)

    def _release(self, key: tuple[str, str]) -> None:
        held = self._held.pop(key, None)
        if held is not None:
            self._log(key, held[2])

    def _release_all(self, older_than: float | None = None) -> None:
        now = time.monotonic()
        for key in sorted(self._held, key=lambda k: self._held[k][0]):
            if older_than is None or now - self._held[key][0] >= older_than:
                self._release(key)

    def _flush_loop(self) -> None:
        """Release what waited ``coalesce_s``; rewrite the received checkpoint."""
        tick = min(self._coalesce_s / 2, CHECKPOINT_S) if self._coalesce_s > 0 else CHECKPOINT_S
        last_checkpoint = time.monotonic()
        while not self._stop_flusher.wait(tick):
            with self._lock:
                if self._closed:
                    return
                if self._coalesce_s > 0:
                    self._release_all(older_than=self._coalesce_s)
                self._settled_blueprint(time.monotonic())
                if time.monotonic() - last_checkpoint >= CHECKPOINT_S:
                    self._checkpoint()
                    last_checkpoint = time.monotonic()

    def _checkpoint(self) -> None:
        """``recording/received``: what has been handed to Rerun, per source and stream."""
        text = json.dumps(self._counts(logged=True), sort_keys=True)
        if text != self._checkpointed:
            self._checkpointed = text
            self._static(Paths.RECEIVED, rr.TextDocument(text, media_type="application/json"))

    # -- results -------------------------------------------------------------------------------
    def _counts(self, logged: bool = False) -> dict[str, dict[str, dict[str, int]]]:
        out: dict[str, dict[str, dict[str, int]]] = {}
        for (source, stream), b in sorted(self._books.items()):
            batches, rows = (b.logged_batches, b.logged_rows) if logged else (b.batches, b.rows)
            out.setdefault(source, {})[stream] = {"batches": batches, "rows": rows}
        return out

    def counts(self) -> dict[str, dict[str, dict[str, int]]]:
        """Distinct batches and rows received per source and stream (as ``telemetry_sent``)."""
        with self._lock:
            return self._counts()

    def stats(self) -> dict[str, Any]:
        """Counts plus duplicates, logging errors, batches after close, and seq gaps."""
        with self._lock:
            streams = {}
            for (source, stream), b in sorted(self._books.items()):
                top = max(b.seqs) + 1 if b.seqs else 0
                gaps = sorted(set(range(top)) - b.seqs)
                streams[f"{source}:{stream}"] = {
                    "batches": b.batches,
                    "rows": b.rows,
                    "duplicates": b.duplicates,
                    "errors": b.errors,
                    "missing_seq": gaps[:100],
                    "missing": len(gaps),
                }
            books = self._books.values()
            return {
                "streams": streams,
                "late": self._late,
                "team_error_late": self.router.team.late,
                "errors": sum(b.errors for b in books),
                "duplicates": sum(b.duplicates for b in books),
                "batches": sum(b.batches for b in books),
                "rows": sum(b.rows for b in books),
            }

    def missing_seq(self, sent: dict) -> dict[str, list[int]]:
        """Per stream of ``sent`` ({source: {stream: {batches, rows}}}), the batch seqs not here."""
        with self._lock:
            out = {}
            for source, per in sorted(sent.items()):
                for stream, s in sorted(per.items()):
                    b = self._books.get((source, stream), StreamBooks())
                    gaps = sorted(set(range(int(s["batches"]))) - b.seqs)
                    if gaps:
                        out[f"{source}:{stream}"] = gaps[:100]
            return out

    # -- closing -------------------------------------------------------------------------------
    def flush(self) -> None:
        """Log what is held, checkpoint, and push it all to the file (which stays open)."""
        with self._lock:
            if not self._closed:
                self._release_all()
                self._checkpoint()
                if self.enabled:
                    self._rec.flush()

    def close(self) -> None:
        """Send what waits (held batches, team error, markers), flush, finalise the file.

        Idempotent and thread-safe.
        """
        self._stop_flusher.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._release_all()
                self.router.finish()
                self._checkpoint()
                self._settled_blueprint()
            except Exception:
                log.exception("recorder: final rows failed")
            if self.enabled:
                try:
                    self._rec.flush()
                finally:
                    self._rec.disconnect()  # writes the footer of the file sink

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def merge(msgs: list[Telemetry]) -> Telemetry:
    """Consecutive batches of one stream (same columns) as one."""
    if len(msgs) == 1:
        return msgs[0]
    lines: list[str] = []
    for m in msgs:
        n = len(m.ticks)
        got = m.text.split("\n")[:n] if m.text else []
        lines += got + [""] * (n - len(got))
    first = msgs[0]
    return Telemetry(
        first.source,
        first.stream,
        first.seq,
        first.columns,
        np.concatenate([m.ticks for m in msgs]),
        np.concatenate([m.times for m in msgs]),
        np.concatenate([m.values for m in msgs]),
        "\n".join(lines) if any(lines) else "",
    )
