"""Where each telemetry stream goes in the recording, and what is derived from several.

:class:`Router` takes one batch (:class:`bus.messages.Telemetry`) at a time
and turns it into ``send_columns`` calls on the entities of
:class:`dashboards.paths.Paths`:

=====================  ==================  =============================================
source                 stream              entities
=====================  ==================  =============================================
``plant``              ``robot/<i>``       pose, heading, trail, tilt, speed, torques
``plant``              ``world``           min clearance
any                    ``events``          ``events/<kind>`` by the kind's name in
                                           ``formation.telemetry.EVENT_KINDS`` (read at
                                           run time, so new kinds route themselves);
                                           unknown kinds to ``events/other``;
                                           collision/contact and fall markers on the map
``agent/<i>``          ``protocol``        u1, u2, u3, V, slot, target, e_i, formation
``agent/<i>``          ``controller``      every column, grouped by the name before a
                                           ``_<digit>`` suffix (any controller)
any                    ``bus``             per link (and per channel, when the stream
                                           has a ``channel`` column): counts and delays
anything else                              ``plots/misc/<source>/<stream>``, raw
=====================  ==================  =============================================

Derived: the team error (waits until every robot's e_i and the plant's
fallen flags of a tick are in, computed by :func:`formation.history.team_error`)
and the collision/fall markers (placed at the robot's position at the
event's tick, which may arrive in a later batch).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
import rerun as rr

from bus.messages import Telemetry
from dashboards import scene
from dashboards.blueprint import Layout
from dashboards.columns import D_ORIGINS, D_POSITIONS, D_VECTORS, indexes, scalars, strip, vec2
from dashboards.paths import PROTOCOL_VECTORS, Paths, column_groups
from dashboards.runinfo import RunInfo
from formation import telemetry as tm
from formation.history import team_error

# (entity, index columns, component columns): RecordingStream.send_columns's arguments
Send = Callable[[str, Sequence[rr.TimeColumnLike], Iterable[rr.ComponentColumn]], None]

TRAIL_DT = 0.2  # s between trail points (the trail is re-sent whole, once per batch)
HEADING_ARROW = 1.0  # m
STALE_S = 5.0  # a tick's team error waiting this long (wall) for a robot goes out without it
# (series name, plant robot column): formation.telemetry.ROBOT_COLUMNS names the columns.
ROBOT_SERIES = (
    ("tilt", "theta"),
    ("tilt_rate", "theta_dot"),
    ("speed", "p_dot"),
    ("C_L", "C_L"),
    ("C_R", "C_R"),
)
WORLD_SERIES = ("min_clearance_obstacle", "min_clearance_robot", "min_clearance_so_far")
# Text-log level per event kind (formation.telemetry.EVENT_KINDS; the rest are INFO). A
# collision is a contact event of the plant (robot-obstacle, robot-wall or robot-robot).
EVENT_LEVELS = {
    "collision": "ERROR", "fall": "ERROR", "crash": "ERROR", "gone": "ERROR",
    "fault": "WARN", "restart": "WARN", "pause": "WARN", "firmware_on": "WARN",
}  # fmt: skip
MARKERS = {"collision": Paths.COLLISIONS, "fall": Paths.FALLS}
CHANNELS = tm.BUS_CHANNELS  # the bus stream's channel column


def agent_index(source: str) -> int | None:
    """``agent/<i>`` -> i, else None."""
    head, _, tail = source.partition("/")
    return int(tail) if head == "agent" and tail.isdigit() else None


def robot_index(stream: str) -> int | None:
    """``robot/<i>`` -> i, else None."""
    head, _, tail = stream.partition("/")
    return int(tail) if head == "robot" and tail.isdigit() else None


def event_kind(code: float) -> str:
    """The name of event kind ``code`` in ``formation.telemetry.EVENT_KINDS``, else "other"."""
    kinds = tm.EVENT_KINDS
    k = int(code) if np.isfinite(code) else -1
    return kinds[k] if 0 <= k < len(kinds) else "other"


def _link_end(value: float) -> str:
    return str(int(value)) if value >= 0 else "plant"


class TeamError:
    """e(t) of every protocol tick, once every robot's e_i (and the plant) is in."""

    def __init__(self) -> None:
        self._pending: dict[int, tuple[float, dict[int, float], float]] = {}  # t, e_i, seen
        self._done: set[int] = set()
        self.late = 0  # e_i that came after their tick went out

    def add(self, robot: int, ticks: list[int], times: list[float], errs: list[float]) -> None:
        now = time.monotonic()
        for tick, t, e in zip(ticks, times, errs):
            if tick in self._done:
                self.late += 1
                continue
            self._pending.setdefault(tick, (t, {}, now))[1][robot] = e

    def take(
        self, n: int, plant_done: int | None, fallen_at: dict[int, int], final: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(ticks, times, e) ready to send; ``plant_done`` the last tick every robot's plant
        rows reached (None: no plant stream at all)."""
        now = time.monotonic()
        ready = []
        for tick in sorted(self._pending):
            _, errs, seen = self._pending[tick]
            complete = len(errs) >= n and (plant_done is None or plant_done >= tick)
            if final or complete or now - seen > STALE_S:
                ready.append(tick)
        if not ready:
            return None
        width = max([n, *(max(self._pending[k][1], default=-1) + 1 for k in ready)])
        errors = np.full((len(ready), width), np.nan)
        times = np.empty(len(ready))
        for row, tick in enumerate(ready):
            t, errs, _ = self._pending.pop(tick)
            self._done.add(tick)
            times[row] = t
            for i, e in errs.items():
                if not (i in fallen_at and fallen_at[i] <= tick):  # fallen: not in the mean
                    errors[row, i] = e
        return np.array(ready), times, team_error(errors)


class Router:
    """Turns telemetry batches into entity rows (see the module docstring).

    ``send(entity, indexes, columns)`` and ``static(entity, archetype)`` log;
    ``on_layout(layout)`` is told what the data taught about the layout (the
    controller's series groups from its first batch; the plant's own bus
    stream), so the recorder can re-send the blueprint.
    Not thread-safe: the recorder calls it under its lock.
    """

    def __init__(
        self,
        info: RunInfo | None,
        send: Send,
        static: scene.Static,
        on_layout: Callable[[Layout], None] | None = None,
    ) -> None:
        self.info = info
        self._send = send
        self._static = static
        self._on_layout = on_layout
        self.controller = (info.controller if info is not None else "") or "controller"
        self.layout = Layout()
        self.n = info.n_robots if info is not None else 0
        self._styled: set[str] = {f"robot/{i}" for i in range(self.n)}  # scene styled them
        self._trail: dict[int, tuple[np.ndarray, int]] = {}  # points buffer, used
        self._trail_next: dict[int, float] = {}
        self._recent_pos: dict[int, deque] = {}
        self._plant_tick: dict[int, int] = {}
        self._fallen_at: dict[int, int] = {}
        self._target_tick = -1
        self._targets: dict[int, tuple[float, float, float, float]] = {}  # tick: t, D, x, y
        self.team = TeamError()
        self._pending_markers: list[dict[str, Any]] = []
        self._markers: dict[str, list[dict[str, Any]]] = {p: [] for p in set(MARKERS.values())}

    # -- dispatch -----------------------------------------------------------------------------
    def route(self, msg: Telemetry, ends: Sequence[int] | None = None) -> None:
        """Log one batch where it belongs (raises on a malformed batch: the caller counts).

        ``ends``: where the batches a coalesced ``msg`` holds end (row counts, rising; None:
        one batch), so that what is sent once per batch (the trail) is as without coalescing.
        """
        cols = {name: k for k, name in enumerate(msg.columns)}
        ix = indexes(msg.ticks, msg.times)
        if msg.source == "plant":
            i = robot_index(msg.stream)
            if i is not None:
                return self._robot(i, msg, cols, ix, ends)
            if msg.stream == "world":
                return self._world(msg, cols, ix)
        if msg.stream == "events":
            return self._events(msg, cols)
        if msg.stream == "bus":
            return self._bus(msg, cols)
        i = agent_index(msg.source)
        if i is not None:
            if msg.stream == "protocol":
                return self._protocol(i, msg, cols, ix)
            if msg.stream == "controller":
                return self._controller(i, msg, ix)
        self._misc(msg, ix)

    def notice(self, msg: Telemetry) -> None:
        """What a batch tells of the layout, as it arrives (a recorder that holds batches to
        log them together routes them later): the controller's groups, the plant's links."""
        if msg.stream == "controller" and self.layout.controller_groups is None:
            if agent_index(msg.source) is not None:
                groups = tuple(column_groups(msg.columns))
                self._learn(dataclasses.replace(self.layout, controller_groups=groups))
        elif msg.stream == "bus" and msg.source == "plant" and not self.layout.command_links:
            self._learn(dataclasses.replace(self.layout, command_links=True))

    def finish(self) -> None:
        """Send what still waits (markers, team error), whatever is missing."""
        self._emit_markers(final=True)
        self._emit_team_error(final=True)

    def _ensure_robot(self, i: int) -> None:
        if f"robot/{i}" not in self._styled:
            self._styled.add(f"robot/{i}")
            radius = self.info.robot_radius(i) if self.info is not None else 0.5
            scene.style_robot(self._static, i, radius)
        self.n = max(self.n, i + 1)

    def _learn(self, layout: Layout) -> None:
        self.layout = layout
        if self._on_layout is not None:
            self._on_layout(layout)

    def _style_series(self, path: str, names: list[str], robot: int | None = None) -> None:
        if path not in self._styled:
            self._styled.add(path)
            self._static(path, scene.series_style(names, robot))

    # -- plant ----------------------------------------------------------------------------------
    def _robot(
        self, i: int, msg: Telemetry, cols: dict[str, int], ix: list, ends: Sequence[int] | None
    ) -> None:
        v = msg.values
        self._ensure_robot(i)
        xy = v[:, [cols["x"], cols["y"]]]
        self._send(Paths.robot(i), ix, [vec2(D_POSITIONS, xy)])
        if "psi" in cols:
            psi = v[:, cols["psi"]]
            arrows = HEADING_ARROW * np.stack([np.cos(psi), np.sin(psi)], axis=1)
            self._send(Paths.heading(i), ix, [vec2(D_ORIGINS, xy), vec2(D_VECTORS, arrows)])
        for name, col in ROBOT_SERIES:
            if col in cols:
                self._send(Paths.robot_plot(i, name), ix, [scalars(v[:, cols[col]])])
        self._trail_update(i, msg, xy, ends)
        recent = self._recent_pos.setdefault(i, deque(maxlen=8))
        recent.append((msg.ticks.copy(), xy.copy()))
        self._plant_tick[i] = max(self._plant_tick.get(i, -1), int(msg.ticks[-1]))
        if "fallen" in cols and i not in self._fallen_at:
            down = np.flatnonzero(v[:, cols["fallen"]] > 0.5)
            if len(down):
                self._fallen_at[i] = int(msg.ticks[down[0]])
        self._emit_markers()
        self._emit_team_error()

    def _trail_update(
        self, i: int, msg: Telemetry, xy: np.ndarray, ends: Sequence[int] | None = None
    ) -> None:
        """The path so far (a point every TRAIL_DT s), re-sent whole at each batch's end
        (``ends``: see :meth:`route`), ending at the robot: one row per batch, one call."""
        buf, used = self._trail.get(i, (np.empty((256, 2), np.float32), 0))
        nxt = self._trail_next.get(i, -np.inf)
        times = msg.times
        strips, start = [], 0
        for end in [len(times)] if ends is None else ends:
            for k in range(start, end):
                if times[k] >= nxt:
                    if used >= len(buf):
                        buf = np.concatenate([buf, np.empty_like(buf)])
                    buf[used] = xy[k]
                    used += 1
                    nxt = times[k] + TRAIL_DT
            # the robot's position at the batch's end closes the strip (not kept)
            strips.append(np.concatenate([buf[:used], xy[end - 1 : end].astype(np.float32)]))
            start = end
        self._trail[i], self._trail_next[i] = (buf, used), nxt
        last = [len(times) - 1] if ends is None else [e - 1 for e in ends]
        self._send(Paths.trail(i), indexes(msg.ticks[last], msg.times[last]), [strip(*strips)])

    def _world(self, msg: Telemetry, cols: dict[str, int], ix: list) -> None:
        have = [cols[c] for c in WORLD_SERIES if c in cols]
        if have:
            self._send(Paths.MIN_CLEARANCE, ix, [scalars(msg.values[:, have])])

    # -- events -------------------------------------------------------------------------------
    def _events(self, msg: Telemetry, cols: dict[str, int]) -> None:
        n = len(msg.ticks)
        lines = msg.text.split("\n") if msg.text else []
        lines += [""] * (n - len(lines))
        v = msg.values
        kinds = [event_kind(v[r, cols["kind"]]) if "kind" in cols else "other" for r in range(n)]
        for r in range(n):
            if not lines[r]:
                vals = ", ".join(f"{c}={v[r, j]:g}" for c, j in cols.items())
                lines[r] = f"{kinds[r]}: {msg.source} {vals}"
        for kind in dict.fromkeys(kinds):
            rows = [r for r in range(n) if kinds[r] == kind]
            level = EVENT_LEVELS.get(kind, "INFO")
            self._send(
                Paths.event(kind),
                indexes(msg.ticks[rows], msg.times[rows]),
                rr.TextLog.columns(
                    text=[f"[{msg.source}] {lines[r]}" for r in rows], level=[level] * len(rows)
                ),
            )
            if kind in MARKERS and "robot" in cols:
                for r in rows:
                    self._pending_markers.append(
                        {
                            "entity": MARKERS[kind],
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
        """Markers whose robot position has arrived; each row shows every marker so far."""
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
            for k, m in enumerate(ms):
                if m["tick"] < since:
                    continue
                shown = ms[: k + 1]
                self._send(
                    entity,
                    indexes(np.array([m["tick"]]), np.array([m["t"]])),
                    rr.Points2D.columns(
                        positions=np.array([s["pos"] for s in shown]),
                        labels=[s["label"] for s in shown],
                    ).partition([len(shown)]),
                )

    # -- agents ------------------------------------------------------------------------------
    def _protocol(self, i: int, msg: Telemetry, cols: dict[str, int], ix: list) -> None:
        v = msg.values
        self._ensure_robot(i)
        for q in PROTOCOL_VECTORS:
            cx, cy = cols.get(f"{q}_x"), cols.get(f"{q}_y")
            if cx is not None and cy is not None:
                self._send(Paths.robot_plot(i, q), ix, [scalars(v[:, [cx, cy]])])
        if "slot_x" in cols:
            slot = v[:, [cols["slot_x"], cols["slot_y"]]]
            self._send(Paths.slot(i), ix, [vec2(D_POSITIONS, slot)])
        for q in ("formation", "detecting", "navigation", "safety", "behind_s"):
            if q in cols:
                self._send(Paths.robot_plot(i, q), ix, [scalars(v[:, cols[q]])])
        if "target_x" in cols and "behind_s" in cols:
            # The team's target, c(t - D) with the largest D an agent holds (agents/pace.py,
            # as the history measures): sent with the team error, once every robot is in.
            cx, cy, cb = cols["target_x"], cols["target_y"], cols["behind_s"]
            for k, (tick, t) in enumerate(zip(msg.ticks.tolist(), msg.times.tolist())):
                old = self._targets.get(tick)
                if tick > self._target_tick and (old is None or v[k, cb] > old[1]):
                    self._targets[tick] = (t, float(v[k, cb]), float(v[k, cx]), float(v[k, cy]))
        if "error" in cols:
            err = v[:, cols["error"]]
            self._send(Paths.robot_error(i), ix, [scalars(err)])
            self.team.add(i, msg.ticks.tolist(), msg.times.tolist(), err.tolist())
            self._emit_team_error()

    def _emit_team_error(self, final: bool = False) -> None:
        n = max(self.n, 1)
        plant_done = (
            min((self._plant_tick.get(i, -1) for i in range(n)), default=-1)
            if self._plant_tick
            else None
        )
        got = self.team.take(n, plant_done, self._fallen_at, final)
        if got is not None:
            ticks, times, e = got
            self._send(Paths.TEAM_ERROR, indexes(ticks, times), [scalars(e)])
            ready = [k for k in ticks.tolist() if k in self._targets]
            if ready:
                rows = [self._targets.pop(k) for k in ready]
                at = indexes(np.array(ready), np.array([r[0] for r in rows]))
                self._send(Paths.TARGET, at, [vec2(D_POSITIONS, np.array([r[2:] for r in rows]))])
                self._target_tick = max(self._target_tick, ready[-1])

    def _controller(self, i: int, msg: Telemetry, ix: list) -> None:
        """Any controller's columns, one series group per name before ``_<digit>``."""
        groups = column_groups(msg.columns)
        if self.layout.controller_groups is None:
            self._learn(dataclasses.replace(self.layout, controller_groups=tuple(groups)))
        v = msg.values
        cols = {name: k for k, name in enumerate(msg.columns)}
        for group, names in groups.items():
            path = Paths.controller(i, self.controller, group)
            self._style_series(path, [f"{c} {i}" for c in names], i)
            self._send(path, ix, [scalars(v[:, [cols[c] for c in names]])])

    def _bus(self, msg: Telemetry, cols: dict[str, int]) -> None:
        """Per link into the source (an agent, or the plant's command links), per channel."""
        i = agent_index(msg.source)
        dst = str(i) if i is not None else msg.source.replace("/", "_")
        if msg.source == "plant" and not self.layout.command_links:
            self._learn(dataclasses.replace(self.layout, command_links=True))
        v = msg.values
        n = len(v)
        src = v[:, cols["src"]] if "src" in cols else np.full(n, -1.0)
        chan = v[:, cols["channel"]] if "channel" in cols else None
        counts = [c for c in ("sent", "delivered", "dropped", "duplicated") if c in cols]
        delays = [c for c in ("delay_median", "delay_p99", "delay_max") if c in cols]
        keys = np.stack([src, chan if chan is not None else np.zeros(n)], axis=1)
        for s, c in np.unique(keys, axis=0):
            rows = np.flatnonzero((keys[:, 0] == s) & (keys[:, 1] == c))
            channel = None
            if chan is not None:
                k = int(c)
                channel = CHANNELS[k] if 0 <= k < len(CHANNELS) else f"channel_{k}"
            name = _link_end(s)
            ix = indexes(msg.ticks[rows], msg.times[rows])
            for group, names in (("counts", counts), ("delay", delays)):
                if names:
                    path = Paths.bus_link(name, dst, group, channel)
                    self._style_series(path, [f"{name}->{dst} {c}" for c in names])
                    self._send(path, ix, [scalars(v[rows][:, [cols[c] for c in names]])])

    def _misc(self, msg: Telemetry, ix: list) -> None:
        if not msg.columns:
            return
        path = Paths.misc(msg.source, msg.stream)
        self._style_series(path, list(msg.columns))
        self._send(path, ix, [scalars(msg.values)])
