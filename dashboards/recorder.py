"""Telemetry to Rerun: every state, formation error and obstacle event of a run, in a .rrd.

:class:`Recorder` takes :class:`bus.messages.Telemetry` batches (the streams
of :mod:`formation.telemetry`) and logs them with ``send_columns`` on an
explicit :class:`rerun.RecordingStream`: one call per batch and entity (or
per few batches that arrive together, see ``coalesce_s``), never one per
row, with explicit ``sim_time``/``tick`` index columns (the
stateful ``rr.set_time`` is per thread, and the recorder may be fed from a
Zenoh callback thread). Entity paths are in :mod:`dashboards.blueprint`.

In process, the recorder is the telemetry sink of ``run_inprocess``; over
the bus, :class:`BusRecorder` subscribes to a run's telemetry keys and feeds
it from a worker thread (Zenoh callbacks only decode and enqueue). A
standalone recorder process (``formation record`` / :func:`main_record`)
runs until the launcher's STOP or SIGTERM/SIGINT, then prints its counts as
one JSON line.

Known traps (rerun-sdk 0.41), handled here:

* ``rr.spawn`` without a display, or a gRPC sink with nothing listening,
  stalls logging for seconds and drops data: ``view=True`` only connects to
  a viewer that is already listening, or spawns one when there is a
  display; otherwise it warns and records to the file only;
* a file sink left by SIGTERM/SIGKILL lacks its footer: :meth:`Recorder.close`
  finalises the file, :func:`install_signal_handlers` makes SIGTERM/SIGINT
  unwind through it, and :func:`repair_recording` (``rerun rrd merge``)
  rewrites a damaged file;
* ``rerun.dataframe`` is gone: :func:`dashboards.report.read_recording` reads
  files back through ``rerun.chunk.RrdReader``.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import functools
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from bus.messages import Telemetry
from dashboards.blueprint import (
    L1_GROUPS,
    PID_GROUPS,
    PROTOCOL_VECTORS,
    TICK,
    TIME,
    Paths,
    blueprint_for,
)
from formation.telemetry import EVENT_KINDS

log = logging.getLogger("dashboards.recorder")

VIEWER_PORT = 9876
EVENT_LEVELS = {"collision": "ERROR", "fall": "ERROR", "fault": "WARN", "switch": "INFO"}
TRAIL_DT = 0.2  # s between trail points (the trail is re-sent whole, once per batch)
HEADING_ARROW = 1.0  # m
SLOT_RADIUS = 0.18
TARGET_RADIUS = 0.25
STALE_S = 5.0  # a tick's team error waiting this long (wall) for a robot goes out without it

# tab10, as dashboards.figures.COLOURS
COLOURS = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip
GREY, LIGHT, BLACK, RED = (90, 90, 90), (170, 170, 170), (20, 20, 20), (230, 30, 30)


def colour(i: int) -> tuple[int, int, int]:
    return COLOURS[i % len(COLOURS)]


# -- columns built straight from numpy (public ComponentColumn / TimeColumnLike API) ----
_VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
_D_SCALARS = rr.Scalars.descriptor_scalars()
_D_POSITIONS = rr.Points2D.descriptor_positions()
_D_ORIGINS = rr.Arrows2D.descriptor_origins()
_D_VECTORS = rr.Arrows2D.descriptor_vectors()
_D_STRIPS = rr.LineStrips2D.descriptor_strips()
_STRIPS = pa.list_(pa.field("item", _VEC2, nullable=False))


class _Batch:
    """A ComponentBatchLike over a ready arrow array."""

    __slots__ = ("_array",)

    def __init__(self, array: pa.Array) -> None:
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


class _Index:
    """A TimeColumnLike over a ready arrow array."""

    __slots__ = ("_name", "_array")

    def __init__(self, name: str, array: pa.Array) -> None:
        self._name, self._array = name, array

    def timeline_name(self) -> str:
        return self._name

    def as_arrow_array(self) -> pa.Array:
        return self._array


def _indexes(ticks: np.ndarray, times: np.ndarray) -> list[_Index]:
    ns = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64)
    return [
        _Index(TICK, pa.array(np.asarray(ticks, dtype=np.int64))),
        _Index(TIME, pa.array(ns.view("timedelta64[ns]"))),
    ]


@functools.lru_cache(maxsize=512)
def _offsets(n: int, k: int = 1) -> pa.Array:
    """List offsets of n rows of k items each."""
    return pa.array(np.arange(0, n * k + 1, k, dtype=np.int32))


def _scalars(values: np.ndarray) -> rr.ComponentColumn:
    """Rows of k scalars (one series each): shape (n,) or (n, k)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    n, k = v.shape
    v = np.where(np.isfinite(v), v, np.nan).ravel()  # +-inf (no obstacle) -> gap
    return rr.ComponentColumn(_D_SCALARS, _Batch(pa.array(v)), offsets=_offsets(n, k))


def _vec2_array(xy: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(xy, dtype=np.float32).ravel()
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=_VEC2)


def _vec2(descriptor, xy: np.ndarray) -> rr.ComponentColumn:
    """One 2D vector per row."""
    return rr.ComponentColumn(descriptor, _Batch(_vec2_array(xy)), offsets=_offsets(len(xy)))


def _strip(points: np.ndarray) -> rr.ComponentColumn:
    """One row holding one line strip through ``points``."""
    strips = pa.ListArray.from_arrays(
        pa.array(np.array([0, len(points)], dtype=np.int32)), _vec2_array(points), type=_STRIPS
    )
    return rr.ComponentColumn(_D_STRIPS, _Batch(strips), offsets=_offsets(1))


def _shade(c: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """``c`` mixed with white by fraction ``f`` (0: c itself)."""
    return tuple(int(v + (255 - v) * 0.7 * f) for v in c)


def circle(x: float, y: float, r: float, n: int = 72) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n + 1)
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


# -- counting ------------------------------------------------------------------------------
@dataclass
class _Count:
    batches: int = 0
    rows: int = 0
    seqs: set[int] = field(default_factory=set)
    seen: set[tuple[int, int]] = field(default_factory=set)  # (seq, first tick)
    duplicates: int = 0
    errors: int = 0


def _agent_index(source: str) -> int | None:
    head, _, tail = source.partition("/")
    return int(tail) if head == "agent" and tail.isdigit() else None


def _robot_index(stream: str) -> int | None:
    head, _, tail = stream.partition("/")
    return int(tail) if head == "robot" and tail.isdigit() else None


def _safe_part(text: str) -> str:
    keep = "".join(c if c.isalnum() or c in "_-" else "_" for c in text.strip())
    return keep or "event"


# -- viewer detection ------------------------------------------------------------------------
def viewer_listening(port: int = VIEWER_PORT, host: str = "127.0.0.1") -> bool:
    """True if something accepts TCP connections on the viewer's gRPC port."""
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
        return True
    return False


def has_display() -> bool:
    """A display a spawned viewer could open a window on."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_plan(port: int = VIEWER_PORT) -> tuple[str, str]:
    """``("connect", url)`` to a running viewer, ``("spawn", url)``, or ``("none", why)``."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if viewer_listening(port):
        return "connect", url
    if not has_display():
        why = "no display (DISPLAY/WAYLAND_DISPLAY unset)"
    elif rerun_executable() is None:
        why = "no rerun viewer binary"
    else:
        return "spawn", url
    return "none", f"{why} and no viewer listening on 127.0.0.1:{port}"


def _venv_rerun() -> Path:
    return Path(sys.executable).parent / "rerun"


def rerun_executable() -> str | None:
    """The ``rerun`` CLI/viewer next to this Python, else on PATH."""
    local = _venv_rerun()
    return str(local) if local.exists() else shutil.which("rerun")


def spawn_viewer(port: int = VIEWER_PORT, timeout: float = 10.0) -> bool:
    """Start the Rerun viewer (detached) and wait until it listens; False if it never does.

    Not ``rr.spawn``: that looks for ``rerun`` on PATH only, and a gRPC sink
    pointed at a viewer that is not there stalls logging.
    """
    exe = rerun_executable()
    if exe is None:
        return False
    subprocess.Popen(
        [exe, "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the viewer outlives the run
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if viewer_listening(port):
            return True
        time.sleep(0.1)
    return False


# -- the recorder ------------------------------------------------------------------------------
class Recorder:
    """Logs telemetry batches of one run to a .rrd file (and a viewer).

    ``path`` None records nothing to disk (only a viewer, if ``view``).
    ``scenario`` (a :class:`formation.scenario.Scenario`, or None) gives the
    static world: obstacles, detection rings, formations, robot sizes, and
    the blueprint. ``on_telemetry`` is thread-safe; ``close`` flushes and
    writes the file's footer (idempotent).

    Batching: every batch is logged with one ``send_columns`` per entity.
    With ``coalesce_s > 0`` (default 0.2), consecutive batches of a stream
    that arrive within that many wall seconds are logged together (at most
    ``max_rows`` rows): a run faster than real time then makes ~10x fewer,
    larger chunks (a 90 s paper run: 12k chunks/32 MB -> ~1.5k/16 MB, and
    a tenth of the logging time), while in a real-time run, whose batches
    arrive 0.25 s apart, each batch still reaches the viewer within
    ``coalesce_s`` of its arrival (a flusher thread sends what waits that
    long). ``coalesce_s=0``: one call per batch and entity, always.
    """

    def __init__(
        self,
        path: str | Path | None,
        scenario: Any,
        run_id: str,
        view: bool = False,
        application_id: str = "formation",
        *,
        coalesce_s: float = 0.2,
        max_rows: int = 1000,
    ) -> None:
        self.path = Path(path) if path is not None else None
        self.scenario = scenario
        self.run_id = run_id
        self.viewing = False
        self._lock = threading.Lock()
        self._closed = False
        self._coalesce_s = float(coalesce_s)
        self._max_rows = int(max_rows)
        self._held: dict[tuple[str, str], tuple[float, int, list[Telemetry]]] = {}
        self.sends = 0  # send_columns calls made
        self._counts: dict[tuple[str, str], _Count] = {}
        self._late = 0
        self.n = scenario.n_agents if scenario is not None else 0
        self._radii = [float(r) for r in scenario.world.robot_radii] if scenario is not None else []
        # derived state
        self._styled: set[str] = set()
        self._trail: dict[int, tuple[np.ndarray, int]] = {}  # points buffer, used
        self._trail_next: dict[int, float] = {}
        self._recent_pos: dict[int, deque] = {}
        self._plant_tick: dict[int, int] = {}
        self._fallen_at: dict[int, int] = {}
        self._errors: dict[int, tuple[float, dict[int, float], float]] = {}  # t, e_i, seen
        self._team_sent: set[int] = set()
        self._team_late = 0
        self._target_tick = -1
        self._pending_markers: list[dict] = []
        self._markers: dict[str, list[dict]] = {Paths.COLLISIONS: [], Paths.FALLS: []}

        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        sinks: list[Any] = [rr.FileSink(str(self.path))] if self.path is not None else []
        plan, what = viewer_plan() if view else ("off", "")
        if plan == "spawn" and not spawn_viewer():
            plan, what = "none", f"the spawned viewer did not listen on port {VIEWER_PORT}"
        if plan == "none":
            msg = f"formation: not viewing live: {what}; recording to {self.path} only"
            log.debug(msg)
            print(msg, file=sys.stderr)
        elif plan in ("spawn", "connect"):
            sinks.append(rr.GrpcSink(what))
            self.viewing = True
        self.enabled = bool(sinks)  # False: counts only (no file, no viewer)
        self._rec = rr.RecordingStream(
            application_id, recording_id=run_id, default_enabled=self.enabled
        )
        if self.enabled:
            self._rec.set_sinks(*sinks)
            self._rec.send_blueprint(blueprint_for(scenario), make_active=True, make_default=True)
            name = f"{scenario.name} {scenario.controller} {run_id}" if scenario else run_id
            self._rec.send_recording_name(name)
            self._log_static()
        self._stop_flusher = threading.Event()
        self._flusher = None
        if self._coalesce_s > 0:
            self._flusher = threading.Thread(
                target=self._flush_loop, name="recorder-flush", daemon=True
            )
            self._flusher.start()

    # -- static ---------------------------------------------------------------------------
    def _static(self, path: str, archetype: Any) -> None:
        if self.enabled:
            self._rec.log(path, archetype, static=True)

    def _log_static(self) -> None:
        sc = self.scenario
        self._static(Paths.TEAM_ERROR, rr.SeriesLines(names=["team"], colors=[BLACK], widths=[2.0]))
        if sc is None:
            return
        w = sc.world
        obs = np.asarray(w.obstacles, dtype=float).reshape(-1, 3)
        det = float(np.max(w.detection_radii)) if len(w.detection_radii) else 0.0
        if len(obs):
            self._static(
                Paths.OBSTACLES,
                rr.Points2D(
                    obs[:, :2],
                    radii=obs[:, 2],
                    colors=[GREY],
                    labels=[f"obstacle {k}" for k in range(len(obs))],
                    show_labels=False,
                ),
            )
            self._static(
                Paths.DETECTION_RINGS,
                rr.LineStrips2D(
                    [circle(x, y, r + det) for x, y, r in obs], colors=[LIGHT], radii=[0.03]
                ),
            )
        self._static(
            Paths.TARGET,
            rr.Points2D.from_fields(
                radii=[TARGET_RADIUS], colors=[BLACK], labels=["target"], show_labels=False
            ),
        )
        for i in range(self.n):
            self._style_robot(i)
        for name, default in (
            (Paths.COLLISIONS, RED),
            (Paths.FALLS, BLACK),
        ):
            self._static(name, rr.Points2D.from_fields(radii=[0.35], colors=[default]))
        self._static(
            Paths.MIN_CLEARANCE,
            rr.SeriesLines(names=["obstacle", "robot", "so far"], colors=[GREY, COLOURS[4], RED]),
        )
        self._static(Paths.SCENARIO, rr.TextDocument(_scenario_text(sc), media_type="text/plain"))
        self._static(
            Paths.SCENARIO_INFO,
            rr.TextDocument(json.dumps(scenario_info(sc, self.run_id)), media_type="text/plain"),
        )
        for f in sc.agents[0].formations:
            pts = f.points(self.n)
            self._static(
                Paths.formation(f.name),
                rr.Points2D(
                    pts,
                    radii=[0.3],
                    colors=[colour(i) for i in range(self.n)],
                    labels=[str(i) for i in range(self.n)],
                ),
            )
            self._static(
                Paths.formation(f.name) + "/outline",
                rr.LineStrips2D([np.vstack([pts, pts[:1]])], colors=[GREY], radii=[0.04]),
            )

    def _style_robot(self, i: int) -> None:
        c = colour(i)
        r = self._radii[i] if i < len(self._radii) else 0.5
        self._styled.add(f"robot/{i}")
        self._static(
            Paths.robot(i),
            rr.Points2D.from_fields(radii=[r], colors=[c], labels=[f"robot {i}"], show_labels=True),
        )
        self._static(Paths.heading(i), rr.Arrows2D.from_fields(colors=[c], radii=[0.05]))
        self._static(Paths.trail(i), rr.LineStrips2D.from_fields(colors=[c], radii=[0.04]))
        self._static(Paths.slot(i), rr.Points2D.from_fields(radii=[SLOT_RADIUS], colors=[c]))
        self._static(Paths.robot_error(i), rr.SeriesLines(names=[f"robot {i}"], colors=[c]))
        for q in ("tilt", "tilt_rate", "speed", "C_L", "C_R", "formation", "detecting"):
            self._static(Paths.robot_plot(i, q), rr.SeriesLines(names=[f"{q} {i}"], colors=[c]))
        light = _shade(c, 0.6)
        for q in PROTOCOL_VECTORS:
            self._static(
                Paths.robot_plot(i, q),
                rr.SeriesLines(names=[f"{q}_x {i}", f"{q}_y {i}"], colors=[c, light]),
            )

    def _style_series(self, path: str, names: list[str], i: int | None = None) -> None:
        if path in self._styled:
            return
        self._styled.add(path)
        kw: dict[str, Any] = {"names": names}
        if i is not None:
            kw["colors"] = [_shade(colour(i), k / max(1, len(names))) for k in range(len(names))]
        self._static(path, rr.SeriesLines(**kw))

    # -- telemetry ---------------------------------------------------------------------------
    def on_telemetry(self, msg: Telemetry) -> None:
        """Log one batch (thread-safe; never raises: failures are counted)."""
        with self._lock:
            if self._closed:
                self._late += 1
                return
            key = (msg.source, msg.stream)
            c = self._counts.get(key)
            if c is None:
                c = self._counts[key] = _Count()
            n = len(msg.ticks)
            c.batches += 1
            c.rows += n
            sig = (msg.seq, int(msg.ticks[0]) if n else -1)
            if sig in c.seen:
                c.duplicates += 1  # counted, not logged twice (a restarted sender is not one)
                return
            c.seen.add(sig)
            c.seqs.add(msg.seq)
            if np.shape(msg.values) != (n, len(msg.columns)) or len(msg.times) != n:
                c.errors += 1
                if c.errors <= 3:
                    log.warning(
                        "recorder: %s/%s seq %d: values %s for %d rows of %d columns",
                        *key, msg.seq, np.shape(msg.values), n, len(msg.columns),
                    )  # fmt: skip
                return
            if n == 0:
                return
            if self._coalesce_s <= 0:
                self._log(key, msg)
                return
            now = time.monotonic()
            held = self._held.get(key)
            if held is not None and held[2][0].columns != msg.columns:
                self._release(key)
                held = None
            if held is None:
                held = (now, 0, [])
            first, rows, msgs = held
            msgs.append(msg)
            rows += n
            if rows >= self._max_rows or now - first >= self._coalesce_s:
                self._held.pop(key, None)
                self._log(key, _merge(msgs))
            else:
                self._held[key] = (first, rows, msgs)

    __call__ = on_telemetry

    def _log(self, key: tuple[str, str], msg: Telemetry) -> None:
        try:
            self._dispatch(msg)
        except Exception:  # a malformed batch must never stop the run
            c = self._counts[key]
            c.errors += 1
            if c.errors <= 3:
                log.exception("recorder: cannot log %s/%s seq %d", *key, msg.seq)

    def _release(self, key: tuple[str, str]) -> None:
        held = self._held.pop(key, None)
        if held is not None:
            self._log(key, _merge(held[2]))

    def _release_all(self, older_than: float | None = None) -> None:
        now = time.monotonic()
        for key in sorted(self._held, key=lambda k: self._held[k][0]):
            if older_than is None or now - self._held[key][0] >= older_than:
                self._release(key)

    def _flush_loop(self) -> None:
        while not self._stop_flusher.wait(self._coalesce_s / 2):
            with self._lock:
                if self._closed:
                    return
                self._release_all(older_than=self._coalesce_s)

    def _dispatch(self, msg: Telemetry) -> None:
        cols = {name: k for k, name in enumerate(msg.columns)}
        ix = _indexes(msg.ticks, msg.times)
        if msg.source == "plant":
            i = _robot_index(msg.stream)
            if i is not None:
                return self._on_robot(i, msg, cols, ix)
            if msg.stream == "world":
                return self._on_world(msg, cols, ix)
        if msg.stream == "events":
            return self._on_events(msg, cols)
        i = _agent_index(msg.source)
        if i is not None:
            if msg.stream == "protocol":
                return self._on_protocol(i, msg, cols, ix)
            if msg.stream == "controller":
                return self._on_controller(i, msg, cols, ix)
            if msg.stream == "bus":
                return self._on_bus(i, msg, cols)
        self._on_misc(msg, ix)

    def _send(self, path: str, ix, columns) -> None:
        self.sends += 1
        if self.enabled:
            self._rec.send_columns(path, indexes=ix, columns=columns)

    def _on_robot(self, i: int, msg: Telemetry, cols: dict, ix) -> None:
        v = msg.values
        if f"robot/{i}" not in self._styled:
            self._style_robot(i)
        self.n = max(self.n, i + 1)
        xy = v[:, [cols["x"], cols["y"]]]
        self._send(Paths.robot(i), ix, [_vec2(_D_POSITIONS, xy)])
        if "psi" in cols:
            psi = v[:, cols["psi"]]
            arrows = HEADING_ARROW * np.stack([np.cos(psi), np.sin(psi)], axis=1)
            self._send(Paths.heading(i), ix, [_vec2(_D_ORIGINS, xy), _vec2(_D_VECTORS, arrows)])
        for name, col in (
            ("tilt", "theta"),
            ("tilt_rate", "theta_dot"),
            ("speed", "p_dot"),
            ("C_L", "C_L"),
            ("C_R", "C_R"),
        ):
            if col in cols:
                self._send(Paths.robot_plot(i, name), ix, [_scalars(v[:, cols[col]])])
        self._trail_update(i, msg, xy)
        recent = self._recent_pos.setdefault(i, deque(maxlen=8))
        recent.append((msg.ticks.copy(), xy.copy()))
        self._plant_tick[i] = max(self._plant_tick.get(i, -1), int(msg.ticks[-1]))
        if "fallen" in cols and i not in self._fallen_at:
            down = np.flatnonzero(v[:, cols["fallen"]] > 0.5)
            if len(down):
                self._fallen_at[i] = int(msg.ticks[down[0]])
        self._emit_markers()
        self._emit_team_error()

    def _trail_update(self, i: int, msg: Telemetry, xy: np.ndarray) -> None:
        """The path so far (a point every TRAIL_DT s), re-sent whole at the batch's end."""
        buf, used = self._trail.get(i, (np.empty((256, 2), np.float32), 0))
        nxt = self._trail_next.get(i, -np.inf)
        for k, t in enumerate(msg.times):
            if t >= nxt:
                if used + 1 >= len(buf):  # room for this point and the current position
                    buf = np.concatenate([buf, np.empty_like(buf)])
                buf[used] = xy[k]
                used += 1
                nxt = t + TRAIL_DT
        self._trail[i], self._trail_next[i] = (buf, used), nxt
        buf[used] = xy[-1]  # ends at the robot (not kept: overwritten next batch)
        self._send(
            Paths.trail(i), _indexes(msg.ticks[-1:], msg.times[-1:]), [_strip(buf[: used + 1])]
        )

    def _on_world(self, msg: Telemetry, cols: dict, ix) -> None:
        names = ("min_clearance_obstacle", "min_clearance_robot", "min_clearance_so_far")
        have = [cols[c] for c in names if c in cols]
        if have:
            self._send(Paths.MIN_CLEARANCE, ix, [_scalars(msg.values[:, have])])

    def _on_events(self, msg: Telemetry, cols: dict) -> None:
        n = len(msg.ticks)
        lines = msg.text.split("\n") if msg.text else []
        lines += [""] * (n - len(lines))
        v = msg.values
        kinds = []
        for r in range(n):
            kind = ""
            if "kind" in cols:
                k = int(v[r, cols["kind"]])
                kind = EVENT_KINDS[k] if 0 <= k < len(EVENT_KINDS) else ""
            if not kind and ":" in lines[r]:
                kind = lines[r].split(":", 1)[0]
            kind = _safe_part(kind or msg.stream)
            if not lines[r]:
                vals = ", ".join(f"{c}={v[r, j]:g}" for c, j in cols.items())
                lines[r] = f"{kind}: {msg.source} {vals}"
            kinds.append(kind)
        for kind in dict.fromkeys(kinds):
            rows = [r for r in range(n) if kinds[r] == kind]
            texts = [f"[{msg.source}] {lines[r]}" for r in rows]
            level = EVENT_LEVELS.get(kind, "INFO")
            self._send(
                Paths.event(kind),
                _indexes(msg.ticks[rows], msg.times[rows]),
                rr.TextLog.columns(text=texts, level=[level] * len(rows)),
            )
            if kind in ("collision", "fall") and "robot" in cols:
                for r in rows:
                    self._pending_markers.append(
                        {
                            "entity": Paths.COLLISIONS if kind == "collision" else Paths.FALLS,
                            "robot": int(v[r, cols["robot"]]),
                            "tick": int(msg.ticks[r]),
                            "t": float(msg.times[r]),
                            "label": lines[r],
                        }
                    )
        self._emit_markers()

    def _position_at(self, i: int, tick: int) -> np.ndarray | None:
        for ticks, xy in reversed(self._recent_pos.get(i, ())):
            if ticks[0] <= tick <= ticks[-1]:
                return xy[int(np.argmin(np.abs(ticks - tick)))]
        recent = self._recent_pos.get(i)
        return recent[-1][1][-1] if recent else None

    def _emit_markers(self, final: bool = False) -> None:
        if not self._pending_markers:
            return
        keep = []
        touched: dict[str, int] = {}
        for m in self._pending_markers:
            i = m["robot"]
            if not final and self._plant_tick.get(i, -1) < m["tick"]:
                keep.append(m)  # the robot's position at that tick has not arrived yet
                continue
            pos = self._position_at(i, m["tick"])
            if pos is None:
                if not final:
                    keep.append(m)
                continue
            m["pos"] = pos
            self._markers[m["entity"]].append(m)
            touched[m["entity"]] = min(touched.get(m["entity"], m["tick"]), m["tick"])
        self._pending_markers = keep
        for entity, since in touched.items():
            ms = sorted(self._markers[entity], key=lambda m: m["tick"])
            for k, m in enumerate(ms):  # every row from the new marker on shows all so far
                if m["tick"] < since:
                    continue
                shown = ms[: k + 1]
                self._send(
                    entity,
                    _indexes(np.array([m["tick"]]), np.array([m["t"]])),
                    rr.Points2D.columns(
                        positions=np.array([s["pos"] for s in shown]),
                        labels=[s["label"] for s in shown],
                    ).partition([len(shown)]),
                )

    def _on_protocol(self, i: int, msg: Telemetry, cols: dict, ix) -> None:
        v = msg.values
        if f"robot/{i}" not in self._styled:
            self._style_robot(i)
        self.n = max(self.n, i + 1)
        for q in PROTOCOL_VECTORS:
            cx, cy = cols.get(f"{q}_x"), cols.get(f"{q}_y")
            if cx is not None and cy is not None:
                self._send(Paths.robot_plot(i, q), ix, [_scalars(v[:, [cx, cy]])])
        if "slot_x" in cols:
            self._send(
                Paths.slot(i), ix, [_vec2(_D_POSITIONS, v[:, [cols["slot_x"], cols["slot_y"]]])]
            )
        for q in ("formation", "detecting"):
            if q in cols:
                self._send(Paths.robot_plot(i, q), ix, [_scalars(v[:, cols[q]])])
        if "target_x" in cols:
            new = msg.ticks > self._target_tick
            if new.any():
                tv = v[new][:, [cols["target_x"], cols["target_y"]]]
                self._send(
                    Paths.TARGET,
                    _indexes(msg.ticks[new], msg.times[new]),
                    [_vec2(_D_POSITIONS, tv)],
                )
                self._target_tick = int(msg.ticks[new][-1])
        if "error" in cols:
            err = v[:, cols["error"]]
            self._send(Paths.robot_error(i), ix, [_scalars(err)])
            now = time.monotonic()
            for tick, t, e in zip(msg.ticks.tolist(), msg.times.tolist(), err.tolist()):
                if tick in self._team_sent:
                    self._team_late += 1  # its tick went out without it (waited too long)
                    continue
                entry = self._errors.setdefault(tick, (t, {}, now))
                entry[1][i] = e
            self._emit_team_error()

    def _emit_team_error(self, final: bool = False) -> None:
        """Send the team error of every tick whose robots have all reported.

        e = sqrt(mean e_i^2) over the robots standing at that tick (fallen:
        from the plant's rows, so a tick also waits for the plant's batch).
        """
        if not self._errors:
            return
        n = max(self.n, 1)
        plant_done = min((self._plant_tick.get(i, -1) for i in range(n)), default=-1)
        now = time.monotonic()
        ready = []
        for tick in sorted(self._errors):
            _, errs, seen = self._errors[tick]
            complete = len(errs) >= n and (plant_done >= tick or not self._plant_tick)
            if final or complete or now - seen > STALE_S:
                ready.append(tick)
        if not ready:
            return
        vals, times = [], []
        for tick in ready:
            t, errs, _ = self._errors.pop(tick)
            self._team_sent.add(tick)
            up = [
                e
                for i, e in errs.items()
                if not (i in self._fallen_at and self._fallen_at[i] <= tick) and np.isfinite(e)
            ]
            vals.append(float(np.sqrt(np.mean(np.square(up)))) if up else np.nan)
            times.append(t)
        self._send(
            Paths.TEAM_ERROR, _indexes(np.array(ready), np.array(times)), [_scalars(np.array(vals))]
        )

    def _on_controller(self, i: int, msg: Telemetry, cols: dict, ix) -> None:
        v = msg.values
        if "w_hat_0" in cols:
            groups = {
                "x_tilde": [c for c in msg.columns if c.startswith("x_tilde_")],
                "w_hat": ["w_hat_0", "w_hat_1"],
                "theta_hat_0": [c for c in msg.columns if c.startswith("theta_hat_0_")],
                "theta_hat_1": [c for c in msg.columns if c.startswith("theta_hat_1_")],
                "sigma_hat": ["sigma_hat_0", "sigma_hat_1"],
                "u_ad": ["u_ad_0", "u_ad_1"],
            }
            for g in L1_GROUPS:
                names = [c for c in groups[g] if c in cols]
                if names:
                    self._style_series(Paths.l1(i, g), names, i)
                    self._send(Paths.l1(i, g), ix, [_scalars(v[:, [cols[c] for c in names]])])
        elif "p_0" in cols:
            for g in PID_GROUPS:
                names = [c for c in (f"{g}_0", f"{g}_1") if c in cols]
                if names:
                    self._style_series(Paths.pid(i, g), names, i)
                    self._send(Paths.pid(i, g), ix, [_scalars(v[:, [cols[c] for c in names]])])
        else:
            self._on_misc(msg, ix)

    def _on_bus(self, dst: int, msg: Telemetry, cols: dict) -> None:
        v = msg.values
        src = v[:, cols["src"]] if "src" in cols else np.full(len(v), -1.0)
        counts = [c for c in ("sent", "delivered", "dropped", "duplicated") if c in cols]
        delays = [c for c in ("delay_median", "delay_p99", "delay_max") if c in cols]
        for s in np.unique(src):
            rows = np.flatnonzero(src == s)
            name = str(int(s)) if s >= 0 else "plant"
            ix = _indexes(msg.ticks[rows], msg.times[rows])
            for group, names in (("counts", counts), ("delay", delays)):
                if names:
                    path = Paths.bus_link(name, dst, group)
                    self._style_series(path, [f"{name}->{dst} {c}" for c in names])
                    self._send(path, ix, [_scalars(v[rows][:, [cols[c] for c in names]])])

    def _on_misc(self, msg: Telemetry, ix) -> None:
        if not msg.columns:
            return
        path = Paths.misc(msg.source, msg.stream)
        self._style_series(path, list(msg.columns))
        self._send(path, ix, [_scalars(msg.values)])

    # -- results -----------------------------------------------------------------------------
    def counts(self) -> dict[str, dict[str, dict[str, int]]]:
        """Received batches and rows per source and stream (shaped like ``telemetry_sent``)."""
        with self._lock:
            out: dict[str, dict[str, dict[str, int]]] = {}
            for (source, stream), c in sorted(self._counts.items()):
                out.setdefault(source, {})[stream] = {"batches": c.batches, "rows": c.rows}
            return out

    def stats(self) -> dict[str, Any]:
        """Counts plus duplicates, logging errors, batches after close, and seq gaps."""
        with self._lock:
            streams = {}
            for (source, stream), c in sorted(self._counts.items()):
                top = max(c.seqs) + 1 if c.seqs else 0
                gaps = sorted(set(range(top)) - c.seqs)
                streams[f"{source}:{stream}"] = {
                    "batches": c.batches,
                    "rows": c.rows,
                    "duplicates": c.duplicates,
                    "errors": c.errors,
                    "missing_seq": gaps[:100],
                    "missing": len(gaps),
                }
            return {
                "streams": streams,
                "late": self._late,
                "team_error_late": self._team_late,
                "errors": sum(c.errors for c in self._counts.values()),
                "batches": sum(c.batches for c in self._counts.values()),
                "rows": sum(c.rows for c in self._counts.values()),
            }

    def compare(self, sent: dict) -> dict[str, Any]:
        """Received vs ``sent`` ({source: {stream: {batches, rows}}}) with missing seqs.

        ``ok`` is True when every sent stream arrived whole (same batches and
        rows, no seq missing) and nothing unexpected arrived.
        """
        with self._lock:  # copies: the counts may grow meanwhile (Zenoh thread)
            got = {
                k: _Count(c.batches, c.rows, set(c.seqs), duplicates=c.duplicates)
                for k, c in self._counts.items()
            }
        streams: dict[str, dict[str, Any]] = {}
        ok = True
        for source, per in sorted(sent.items()):
            for stream, s in sorted(per.items()):
                c = got.get((source, stream), _Count())
                missing = sorted(set(range(int(s["batches"]))) - c.seqs)
                same = c.batches == s["batches"] and c.rows == s["rows"] and not missing
                ok &= same
                streams[f"{source}:{stream}"] = {
                    "sent": {"batches": s["batches"], "rows": s["rows"]},
                    "received": {"batches": c.batches, "rows": c.rows},
                    "missing_seq": missing[:100],
                    "missing": len(missing),
                    "duplicates": c.duplicates,
                    "ok": same,
                }
        unexpected = sorted(f"{src}:{st}" for src, st in got if st not in sent.get(src, {}))
        ok &= not unexpected
        return {"ok": ok, "streams": streams, "unexpected": unexpected}

    # -- closing -----------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def flush(self) -> None:
        """Log what is held and push it all to the sinks (the file stays open)."""
        with self._lock:
            if not self._closed:
                self._release_all()
                if self.enabled:
                    self._rec.flush()

    def close(self) -> None:
        """Send what waits (held batches, team error, markers), flush, finalise the file.

        Idempotent and thread-safe.
        """
        self._stop_flusher.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5)
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._release_all()
                self._emit_markers(final=True)
                self._emit_team_error(final=True)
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


def _merge(msgs: list[Telemetry]) -> Telemetry:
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


def _scenario_text(sc) -> str:
    with contextlib.suppress(OSError, TypeError):
        return Path(sc.source).read_text()
    return f"scenario {sc.name} (source {sc.source!r} not readable)"


def scenario_info(sc, run_id: str = "") -> dict[str, Any]:
    """The facts the report needs to redraw a run from its recording alone."""
    w = sc.world
    cfg = sc.agents[0]
    return {
        "run_id": run_id,
        "scenario": sc.name,
        "scenario_file": str(sc.source),
        "controller": sc.controller,
        "seed": sc.seed,
        "n_robots": sc.n_agents,
        "duration_s": sc.duration,
        "control_period_s": sc.control_period,
        "formation_period_s": sc.formation_period,
        "formation_every": cfg.formation_every,
        "robot_radii": [float(r) for r in w.robot_radii],
        "detection_radii": [float(r) for r in w.detection_radii],
        "obstacles": np.asarray(w.obstacles, dtype=float).reshape(-1, 3).tolist(),
        "formations": [f.name for f in cfg.formations],
        "reference_formation": cfg.reference_formation,
        "faults": faults_info(sc),
    }


def faults_info(sc) -> dict[str, Any]:
    """The injected faults of a scenario as JSON: partitions, loss, delay per link."""
    from bus.faults import describe

    fc = getattr(sc, "fault_config", None)
    if fc is None and getattr(sc, "faults", None):
        from bus.faults import from_dict

        fc = from_dict(sc.faults)
    return {} if fc is None else describe(fc)


# -- signals, repair -------------------------------------------------------------------------
def install_signal_handlers(
    recorder: Recorder, stop: threading.Event | None = None
) -> dict[int, Any]:
    """Make SIGTERM and SIGINT finish the recording instead of truncating it.

    With ``stop``, a signal only sets it (the caller's loop ends and closes
    the recorder). Without, SIGINT raises ``KeyboardInterrupt`` and SIGTERM
    ``SystemExit(143)`` in the main thread, so ``finally`` blocks run, and
    the recorder is closed at exit whatever the caller does. Main thread
    only. Returns the previous handlers (see :func:`restore_signal_handlers`).
    """
    atexit.register(recorder.close)

    def handler(signum, _frame):
        if stop is not None:
            stop.set()
            return
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    previous = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, handler)
    return previous


def restore_signal_handlers(recorder: Recorder, previous: dict[int, Any]) -> None:
    """Undo :func:`install_signal_handlers` (once the recorder is closed)."""
    atexit.unregister(recorder.close)
    for sig, handler in previous.items():
        with contextlib.suppress(Exception):
            signal.signal(sig, handler)


def repair_recording(path: str | Path, out: str | Path | None = None) -> Path:
    """Rewrite a recording that lacks its footer (killed writer) with ``rerun rrd merge``.

    Writes ``out`` (default ``<name>.repaired.rrd``) and returns its path.
    """
    src = Path(path)
    dst = Path(out) if out is not None else src.with_suffix(".repaired.rrd")
    exe = rerun_executable()
    if exe is None:
        raise FileNotFoundError("the rerun CLI is not installed")
    subprocess.run(
        [exe, "rrd", "merge", str(src), "-o", str(dst)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    return dst


def verify_recording(path: str | Path) -> tuple[bool, str]:
    """``rerun rrd verify PATH``: (passed, its output)."""
    exe = rerun_executable()
    if exe is None:
        return False, "the rerun CLI is not installed"
    p = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    return p.returncode == 0, (p.stdout + p.stderr).strip()


# -- over the bus ----------------------------------------------------------------------------
def _check_telemetry(_info, msg) -> None:
    from bus.endpoint import MismatchError

    if not isinstance(msg, Telemetry):
        raise MismatchError(f"{type(msg).__name__} on the telemetry channel")


class BusRecorder:
    """Feeds a :class:`Recorder` from a run's telemetry keys.

    The Zenoh callback only decodes and enqueues (a slow callback stalls
    the whole session); a worker thread logs. Malformed payloads and
    non-telemetry messages are counted (``stats()["subscription"]``) and
    logged by :class:`bus.endpoint.Subscription`, never raised.
    """

    def __init__(self, session, run_id: str, recorder: Recorder) -> None:
        from bus import keys
        from bus.endpoint import Fifo, Subscription
        from bus.messages import decode

        self.recorder = recorder
        self.run_id = run_id
        self._fifo: Fifo[Telemetry] = Fifo()
        self._last_arrival = time.monotonic()
        self._busy = threading.Event()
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

    def _sink(self, _sender, msg: Telemetry) -> None:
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
        while time.monotonic() < deadline:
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

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def record_from_bus(session, run_id: str, recorder: Recorder) -> BusRecorder:
    """Subscribe ``recorder`` to ``formation/<run>/telemetry/*``; close the result to stop."""
    return BusRecorder(session, run_id, recorder)


class RecordingHook:
    """Records a distributed run inside the launcher: ``run_processes(..., on_session=hook)``.

    Called with ``(session, run_id)`` once the bus is up, it opens the
    :class:`Recorder` and a :class:`BusRecorder`; the launcher's ``close()``
    drains (``quiet_s`` of silence) and finalises the file. Then
    ``hook.report(result.extra["telemetry_sent"])`` says what arrived.
    """

    def __init__(
        self, path: str | Path, scenario, view: bool = False, quiet_s: float = 0.3
    ) -> None:
        self.path, self.scenario, self.view, self.quiet_s = Path(path), scenario, view, quiet_s
        self.recorder: Recorder | None = None
        self.bus: BusRecorder | None = None

    def __call__(self, session, run_id: str) -> RecordingHook:
        self.recorder = Recorder(self.path, self.scenario, run_id, view=self.view)
        self.bus = BusRecorder(session, run_id, self.recorder)
        return self

    def close(self) -> None:
        if self.bus is not None:
            self.bus.wait_quiet(self.quiet_s)
            self.bus.close()
        if self.recorder is not None:
            self.recorder.close()

    def report(self, sent: dict) -> dict[str, Any]:
        """For ``result.extra["recording"]``: path, completeness, malformed, file size."""
        if self.recorder is None:
            return {"path": str(self.path), "complete": False, "error": "never attached"}
        cmp = self.recorder.compare(sent)
        return {
            "path": str(self.path),
            "run_id": self.recorder.run_id,
            "complete": cmp["ok"],
            "missing_batches": sum(s["missing"] for s in cmp["streams"].values()),
            "errors": self.recorder.stats()["errors"],
            "malformed": self.bus.stats()["subscription"]["rejected"] if self.bus else 0,
            "file_bytes": self.path.stat().st_size if self.path.exists() else 0,
        }


def run_recorder_process(
    scenario,
    run_id: str,
    out: str | Path,
    *,
    view: bool = False,
    bus_config=None,
    quiet_s: float = 0.3,
    finish_timeout_s: float = 10.0,
    ready=print,
) -> dict[str, Any]:
    """The standalone recorder: record ``run_id`` until STOP or SIGTERM/SIGINT.

    Declares liveliness role ``recorder``, prints ``READY recorder <run>``
    once subscribed (``ready`` is called with that line), waits for a
    :class:`bus.messages.Control` STOP on ``control(run, "launcher")`` or a
    signal, drains for ``quiet_s`` of silence, closes the file and returns
    the counts (the caller prints them). The launcher's STOP "finish" (the
    plant is done, the agents still flush) only starts a ``finish_timeout_s``
    wait for its STOP "exit"; any other STOP text stops at once.
    """
    from bus import keys
    from bus.endpoint import Subscription
    from bus.liveliness import declare_alive
    from bus.messages import Control, ControlKind
    from bus.session import BusConfig, open_session

    cfg = bus_config or BusConfig.resolve(getattr(scenario, "bus", None))
    stop = threading.Event()
    why: dict[str, Any] = {"reason": None}
    recorder = Recorder(out, scenario, run_id, view=view)
    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = install_signal_handlers(recorder, stop)

    finishing = threading.Event()

    def on_control(_sender, msg) -> None:
        if not (isinstance(msg, Control) and msg.kind == ControlKind.STOP):
            return
        why["reason"] = f"STOP from launcher at tick {msg.tick}: {msg.text}".strip(": ")
        if msg.text == "finish":
            # The plant is done; the agents flush their last telemetry, report, and the
            # launcher then says "exit". Keep recording until then (or finish_timeout_s).
            finishing.set()
        else:
            stop.set()

    t0 = time.monotonic()
    try:
        with open_session(cfg) as session:
            token = declare_alive(session, run_id, keys.RECORDER)
            control = Subscription(session, keys.control(run_id, keys.LAUNCHER), on_control)
            bus = BusRecorder(session, run_id, recorder)
            try:
                ready(f"READY recorder {run_id}")
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
                finish_deadline = None
                while not stop.wait(0.2):
                    if finishing.is_set() and finish_deadline is None:
                        finish_deadline = time.monotonic() + finish_timeout_s
                    if finish_deadline is not None and time.monotonic() > finish_deadline:
                        break
                if why["reason"] is None:
                    why["reason"] = "signal"
                bus.wait_quiet(quiet_s)
            finally:
                control.close()
                bus.close()
                bus_stats = bus.stats()
                token.undeclare()
    finally:
        recorder.close()
        restore_signal_handlers(recorder, previous)
    st = recorder.stats()
    return {
        "recorder": run_id,
        "path": str(out),
        "stopped_by": why["reason"],
        "wall_s": round(time.monotonic() - t0, 3),
        "counts": recorder.counts(),
        "batches": st["batches"],
        "rows": st["rows"],
        "errors": st["errors"],
        "missing": {k: v["missing_seq"] for k, v in st["streams"].items() if v["missing"]},
        "malformed": bus_stats["subscription"]["rejected"],
        "subscription": bus_stats["subscription"],
        "file_bytes": Path(out).stat().st_size if Path(out).exists() else 0,
    }


def main_record(argv: list[str] | None = None) -> int:
    """``formation record SCENARIO --run-id ID --out PATH.rrd [--view]`` as a process."""
    from dashboards.commands import add_record_parser, cmd_record

    parser = argparse.ArgumentParser(prog="formation")
    sub = parser.add_subparsers(dest="command", required=True)
    add_record_parser(sub)
    args = parser.parse_args(["record", *(sys.argv[1:] if argv is None else argv)])
    return cmd_record(args)


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main_record())
