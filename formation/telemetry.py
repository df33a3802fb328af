"""Telemetry: what the plant and each agent report for dashboards, as generic batches.

Producers turn world observations and agent internals into rows of named
columns (:class:`bus.messages.Telemetry`); a sink takes the finished
batches. In process the sink feeds a recorder in its own process (a pipe,
dashboards.pipe_recorder); in the distributed runtime it is a bus publisher on
the source's telemetry key. The streams:

======================  ==========================  ==========================================
source                  stream                      rate, columns
======================  ==========================  ==========================================
``plant``               ``robot/<i>``               every tick: the 8 states, C_L, C_R, fallen
``plant``               ``world``                   every tick: min clearance (obstacle, robot)
``plant``               ``events``                  per event: collisions, falls, detections
``agent/<i>``           ``protocol``                every protocol tick: u1, u2, u3, V, the
                                                    assigned point, error, formation, target
``agent/<i>``           ``controller``              every protocol tick: the motion controller's
                                                    own columns (L1 estimates, PID terms, ...)
``agent/<i>``           ``events``                  formation switches
``agent/<i>``, ``plant``  ``bus``                   every protocol tick, per link into the
                                                    process (sensor and share links at an agent,
                                                    command links at the plant): counts and the
                                                    delays observed since the last row
``agent/<i>``, ``plant``  ``events``                injected faults seen on its links (loss,
                                                    partition drops, duplicates)
``plant``               ``events``                  partition start/end; crash, restart, pause,
                                                    resume, gone, back; firmware on/off
======================  ==========================  ==========================================
"""

from __future__ import annotations

import hashlib
import json
import struct
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from itertools import chain
from typing import Any

import numpy as np

from bus.faults import CHANNELS, PLANT, channel_of, delay_quantiles
from bus.messages import DET_KIND, DET_X, DET_Y, Detected, Telemetry

BUS_CHANNELS = CHANNELS  # the bus stream's "channel" column indexes these
OBSTACLE_KIND = int(Detected.OBSTACLE)  # an int: numpy compares with an IntEnum slowly

ROBOT_COLUMNS = (
    "x", "y", "p", "theta", "p_dot", "theta_dot", "psi", "psi_dot", "C_L", "C_R", "fallen",
    "firmware",
)  # fmt: skip
WORLD_COLUMNS = ("min_clearance_obstacle", "min_clearance_robot", "min_clearance_so_far")
PROTOCOL_COLUMNS = (
    "u1_x", "u1_y", "u2_x", "u2_y", "u3_x", "u3_y", "V_x", "V_y", "slot_x", "slot_y",
    "point", "error", "formation", "detecting", "target_x", "target_y", "p_ref", "v_ref",
    "psi_ref", "estimate_x", "estimate_y", "team", "navigation", "safety", "behind_s",
)  # fmt: skip
# The "navigation" and "safety" columns: indexes into these (-1: a mode not listed here),
# the modes agents/navigation.py's NavigationResult and agents/safety.py's SafetyResult
# take ("off": that layer is off).
NAVIGATION_MODES = ("off", "direct", "detour", "route", "reform", "trail", "give_way")
SAFETY_MODES = ("off", "nominal", "filtered", "robot_slack", "least_violation")
EVENT_COLUMNS = ("robot", "other", "value")  # every "events" stream: kind + these
EVENT_KINDS = ("collision", "fall", "detection", "switch", "fault", "crash", "restart", "pause",
               "resume", "gone", "back", "firmware_on", "firmware_off")  # fmt: skip
# channel: index into bus.faults.CHANNELS; src, dst: agent ids, -1 for the plant.
BUS_COLUMNS = ("channel", "src", "dst", "sent", "delivered", "dropped", "duplicated",
               "partitioned", "out_of_range", "delay_median", "delay_p99", "delay_max")  # fmt: skip

Sink = Callable[[Telemetry], None]


@dataclass
class Stream:
    """Rows of one stream, flushed to the sink in batches of ``batch`` rows."""

    source: str
    name: str
    columns: tuple[str, ...]
    sink: Sink
    batch: int = 50
    seq: int = 0
    rows_sent: int = 0
    # One tuple per row (tick, t, values, text): a row is added by one append, so a signal
    # raised between two bytecodes (Ctrl-C while a row is added) leaves whole rows only.
    _rows: list[tuple[int, float, Any, str]] = field(default_factory=list)

    def add(self, tick: int, t: float, values, text: str = "") -> None:
        # values are converted once per batch, in flush()
        self._rows.append((int(tick), float(t), values, text.replace("\n", " ") if text else ""))
        if len(self._rows) >= self.batch:
            self.flush()

    def add_rows(self, tick: int, t: float, rows: Sequence[Any]) -> None:
        """Rows of one tick without text (each row's values as :meth:`add` takes them): the
        same batches as one :meth:`add` per row."""
        tick, t = int(tick), float(t)
        out, batch = self._rows, self.batch
        for values in rows:
            out.append((tick, t, values, ""))
            if len(out) >= batch:
                self.flush()
                out = self._rows

    def flush(self) -> None:
        rows = self._rows
        if not rows:
            return
        ticks, times, values, texts = zip(*rows, strict=True)
        batch = (
            np.array(ticks, dtype=np.int64),
            np.array(times),
            float_rows(values, len(self.columns)),
            "\n".join(texts) if any(texts) else "",
        )
        self._rows = []  # once the batch is built: an interrupt before leaves the rows here
        self.emit(*batch)

    def emit(
        self, ticks: np.ndarray, times: np.ndarray, values: np.ndarray, text: str = ""
    ) -> None:
        """Send one batch of rows built elsewhere (:meth:`Telemetrist.plant_rows`)."""
        msg = Telemetry(self.source, self.name, self.seq, self.columns, ticks, times, values, text)
        self.seq += 1
        self.rows_sent += len(ticks)
        self.sink(msg)


def float_rows(rows: Sequence[Any], width: int) -> np.ndarray:
    """``np.array(rows, dtype=float).reshape(len(rows), width)``, the same values: rows of
    ``width`` numbers are packed by :mod:`struct` (a float as is, an int as ``float()``
    converts it), 2-3x faster than numpy's conversion of nested lists; anything else
    (None, a scalar for a row, rows of other lengths) is numpy's."""
    n = len(rows)
    try:
        if n and set(map(len, rows)) == {width}:
            out = np.empty((n, width))
            _doubles(n * width).pack_into(out.data, 0, *chain.from_iterable(rows))
            return out
    except (struct.error, TypeError, OverflowError):  # a row without len(), a non-number
        pass
    return np.array(rows, dtype=float).reshape(n, width)


@lru_cache(maxsize=64)
def _doubles(n: int) -> struct.Struct:
    return struct.Struct(f"{n}d")  # native: the bytes of each double, as numpy's float64


class Telemetrist:
    """All the streams of one source, with a count of what was sent (for the recorder)."""

    def __init__(self, source: str, sink: Sink, batch: int = 50):
        self.source, self.sink, self.batch = source, sink, batch
        self.streams: dict[str, Stream] = {}
        self._plant: list[Stream] = []
        # The plant's per-tick rows as the tick had them (one append a tick instead of n + 1
        # rows), made into each stream's batch on flush: :meth:`plant_rows`.
        self._plant_rows: list[tuple[int, float, Any, Any, Any, Any, Any]] = []
        # Batches built from them and not sent yet (an interrupt while one is sent leaves the
        # others here for flush()).
        self._plant_unsent: deque[tuple[Stream, tuple[np.ndarray, np.ndarray, np.ndarray]]] = (
            deque()
        )
        self.link_ends: dict[tuple[str, str], tuple[int, int, int]] = {}  # for link_stats
        self.links: tuple[Any, list[tuple[Any, tuple[int, int, int]]]] | None = None  # ditto

    def stream(self, name: str, columns: tuple[str, ...], batch: int | None = None) -> Stream:
        if name not in self.streams:
            self.streams[name] = Stream(self.source, name, columns, self.sink, batch or self.batch)
        return self.streams[name]

    def plant_streams(self, n: int) -> list[Stream]:
        """The plant's per-tick streams, ``robot/0`` .. ``robot/{n-1}`` then ``world``, looked
        up once per team size (a tick would otherwise format n names)."""
        if len(self._plant) != n + 1:
            self._flush_plant()
            robots = [self.stream(f"robot/{i}", ROBOT_COLUMNS) for i in range(n)]
            self._plant = [*robots, self.stream("world", WORLD_COLUMNS)]
        return self._plant

    def plant_rows(self, tick: int, t: float, states, torques, fallen, firmware,
                   world: tuple[float, float, float]) -> None:  # fmt: skip
        """One tick of the plant's streams: ``states`` (n x 8), ``torques`` (n x 2), ``fallen``
        and ``firmware`` (n) make ``robot/<i>``'s ROBOT_COLUMNS, ``world`` the WORLD_COLUMNS.
        They are kept as given (they must not change afterwards: the plant's observation
        arrays are new each tick) and made into arrays once a batch: for a team of one size,
        the batches of rows added stream by stream; a change of size sends the batch in
        progress first."""
        if len(self._plant) != len(states) + 1:
            self.plant_streams(len(states))
        rows = self._plant_rows
        rows.append((tick, t, states, torques, fallen, firmware, world))  # a signal: whole ticks
        if len(rows) >= self._plant[0].batch:
            self._flush_plant()

    def _flush_plant(self) -> None:
        rows = self._plant_rows
        if rows:
            ticks, times, states, torques, fallen, firmware, world = zip(*rows, strict=True)
            tick_array, time_array = np.array(ticks, dtype=np.int64), np.array(times)
            *robot_streams, world_stream = self._plant
            batches = [(world_stream, (tick_array, time_array, float_rows(world, 3)))]
            if robot_streams:
                k, n = len(rows), len(robot_streams)
                robots = np.empty((n, k, len(ROBOT_COLUMNS)))  # robot i's batch: robots[i]
                # (ticks x robots) rows, each tick's robots in order; copied in as floats
                robots[:, :, :8] = np.concatenate(states).reshape(k, n, 8).transpose(1, 0, 2)
                pairs = float_rows(list(chain.from_iterable(torques)), 2)
                robots[:, :, 8:10] = pairs.reshape(k, n, 2).transpose(1, 0, 2)
                robots[:, :, 10] = np.concatenate(fallen).reshape(k, n).T
                robots[:, :, 11] = np.concatenate(firmware).reshape(k, n).T
                batches[:0] = [(s, (tick_array, time_array, robots[i]))
                               for i, s in enumerate(robot_streams)]  # fmt: skip
            self._plant_unsent.extend(batches)
            self._plant_rows = []  # once they are built, as Stream.flush
        unsent = self._plant_unsent
        while unsent:
            stream, batch = unsent.popleft()
            stream.emit(*batch)

    def flush(self) -> None:
        for s in self.streams.values():
            if self._plant and s is self._plant[0]:
                self._flush_plant()  # where the plant's streams' own batches went before
            s.flush()

    def sent(self) -> dict[str, dict[str, int]]:
        """Batches and rows sent per stream: what the recorder must have received."""
        return {n: {"batches": s.seq, "rows": s.rows_sent} for n, s in self.streams.items()}


# -- producers ---------------------------------------------------------------------------
def plant_tick(tel: Telemetrist, obs, torques: Sequence[tuple[float, float]],
               world_stats, cmin_obs: float, cmin_rob: float) -> None:  # fmt: skip
    """The plant's per-tick rows: every robot's state and torques, and the smallest
    clearances now (robot-object, robot-robot: :meth:`plant.world.World.last_minima`)."""
    tel.plant_rows(int(obs.tick), float(obs.t), obs.states, tuple(torques), obs.fallen,
                   obs.firmware, (cmin_obs, cmin_rob, world_stats.min_clearance))  # fmt: skip


def _events(tel: Telemetrist) -> Stream:
    return tel.stream("events", ("kind", *EVENT_COLUMNS), batch=1)


def plant_events(tel: Telemetrist, events) -> None:
    """Collisions, falls and firmware take-overs as event rows with a text line each."""
    s = _events(tel)
    for ev in events:
        kind = EVENT_KINDS.index(ev.kind) if ev.kind in EVENT_KINDS else -1
        text = f"{ev.kind}: robot {ev.robot}"
        if ev.other >= 0:
            text += f" with {ev.other_kind} {ev.other}"
        text += f" (clearance {ev.distance:.3f} m)" if ev.kind == "collision" else ""
        s.add(ev.tick, ev.t, [kind, ev.robot, ev.other, ev.distance], text)


class DetectionOnsets:
    """Tracks which (robot, obstacle) pairs are in detection range, to report onsets."""

    def __init__(self, scan_every: int = 1) -> None:
        self.active: set[tuple[int, int]] = set()
        self.scan_every = scan_every

    def update(self, obs) -> tuple[set, list[dict]]:
        """The pairs that start being detected at this scan, and their distances
        (``dist[robot][obstacle]``, for those pairs only)."""
        if obs.tick % self.scan_every:
            return set(), []  # no scan this tick: nothing new is known
        # rows as floats: indexing an array row by row costs more than converting it
        seen = {(i, int(row[1])): row for i, det in enumerate(obs.detections) if len(det)
                for row in det.tolist() if row[DET_KIND] == OBSTACLE_KIND}  # fmt: skip
        new = seen.keys() - self.active
        self.active = set(seen)
        dist: list[dict] = [{} for _ in obs.detections] if new else []
        for i, k in new:
            row = seen[i, k]
            dist[i][k] = float(
                np.hypot(row[DET_X] - obs.states[i, 0], row[DET_Y] - obs.states[i, 1])
            )
        return new, dist


def detection_events(tel: Telemetrist, tick: int, t: float, new: set, det_by_robot) -> None:
    """A row per (robot, obstacle) pair that starts being detected."""
    s = _events(tel)
    for i, k in sorted(new):
        row = det_by_robot[i][k]
        s.add(tick, t, [EVENT_KINDS.index("detection"), i, k, row],
              f"detection: robot {i} sees obstacle {k} at {row:.2f} m")  # fmt: skip


def agent_protocol(tel: Telemetrist, agent, tick: int, t: float) -> None:
    """An agent's protocol and controller internals at a protocol tick."""
    tt = agent.telemetry
    true = agent.cfg.target.at(agent.schedule.time(t))  # on the team's schedule (agents/pace.py)
    ref = agent.X_ref
    est = tt.target
    tel.stream("protocol", PROTOCOL_COLUMNS).add(
        tick,
        t,
        [*tt.u1, *tt.u2, *tt.u3, *tt.V, *tt.slot, tt.point, tt.error, agent.formation,
         float(tt.detecting), true[0], true[1], ref[0], ref[2], ref[4], est[0], est[1], tt.team,
         _NAVIGATION_INDEX.get(tt.navigation, -1), _SAFETY_INDEX.get(tt.safety, -1),
         agent.schedule.behind],
    )  # fmt: skip
    c = agent.controller
    if c.columns:
        tel.stream("controller", tuple(c.columns)).add(tick, t, c.telemetry_row())


# a mode's index in NAVIGATION_MODES, SAFETY_MODES (-1: a mode not listed)
_NAVIGATION_INDEX = {m: i for i, m in enumerate(NAVIGATION_MODES)}
_SAFETY_INDEX = {m: i for i, m in enumerate(SAFETY_MODES)}


def agent_switches(tel: Telemetrist, agent, already: int) -> int:
    """Formation switches since the ``already`` first ones; returns the new count."""
    s = _events(tel)  # made here first (batch 1) in an agent, switches or not
    if len(agent.switches) == already:
        return already
    names = [f.name for f in agent.cfg.formations]
    for sw in agent.switches[already:]:
        tick = int(round(sw.t / agent.cfg.control_period))
        s.add(tick, sw.t, [EVENT_KINDS.index("switch"), agent.id, sw.from_formation, sw.to_formation],
              f"switch: robot {agent.id} {names[sw.from_formation]} -> {names[sw.to_formation]}")  # fmt: skip
    return len(agent.switches)


def _endpoint_number(who: str) -> int:
    return -1 if who == PLANT else int(who)


def link_stats(tel: Telemetrist, injector, tick: int, t: float) -> None:
    """Counters of every link into this process, and the delays observed since the last row."""
    stats = injector.all_stats()
    links = tel.links
    if links is None or links[0] is not injector or len(links[1]) != len(stats):
        links = tel.links = (injector, _link_heads(tel, stats))  # links are only ever added
    rows = []
    for lk, head in links[1]:
        st = stats[lk]
        n, seen = len(st.delays), st.reported
        d = _NO_DELAYS if n == seen else _quantiles(st.delays, seen)  # those since its last row
        st.reported = n
        rows.append((*head, st.sent, st.delivered, st.dropped, st.duplicated, st.partitioned,
                     st.out_of_range, *d))  # fmt: skip
    tel.stream("bus", BUS_COLUMNS).add_rows(tick, t, rows)


def _link_heads(tel: Telemetrist, stats) -> list[tuple[Any, tuple[int, int, int]]]:
    """Each link in order, with BUS_COLUMNS' channel, src, dst (the same for every row)."""
    ends = tel.link_ends
    for lk in stats:
        if lk not in ends:
            ends[lk] = (CHANNELS.index(channel_of(lk)), _endpoint_number(lk[0]),
                        _endpoint_number(lk[1]))  # fmt: skip
    return [(lk, ends[lk]) for lk in sorted(stats)]


_NO_DELAYS = (np.nan, np.nan, np.nan)


def _quantiles(delays, seen: int) -> tuple[float, float, float]:
    """:func:`bus.faults.delay_quantiles` of ``delays[seen:]`` bit for bit, without its sort
    when they are all one value (one delay; a perfect link's zeros): its interpolation
    ``x + (x - x) * f`` is then ``x + 0.0`` (``+0.0`` for either zero, NaN for an infinity),
    the max the last. ``delays``: an ``array("d")`` or a list (``count`` compares as ``==``)."""
    x = delays[-1]
    if len(delays) > seen + 1:
        new = delays[seen:]
        if new.count(x) != len(new):
            return delay_quantiles(new)
    q = x + (x - x) * 0.0
    return q, q, x


def fault_events(tel: Telemetrist, tick: int, t: float, faults) -> None:
    """One event per injected fault: (what, src, dst, t_send) records from an Inbox."""
    s = tel.stream("events", ("kind", *EVENT_COLUMNS), batch=50)
    for what, src, dst, t_send in faults:
        chan = channel_of((src, dst))
        s.add(tick, t, [EVENT_KINDS.index("fault"), _endpoint_number(dst), _endpoint_number(src),
                        t_send], f"fault: {what} on {chan} {src}->{dst} sent at {t_send:.3f} s")  # fmt: skip


def partition_events(tel: Telemetrist, partitions, t_prev: float, t: float, tick: int) -> None:
    """Partition windows that open or close in (t_prev, t]."""
    if not partitions:  # the common case, every plant tick
        return
    s = _events(tel)
    for k, p in enumerate(partitions):
        if p.links is None:
            links = "all " + "/".join(sorted(p.channels)) + " links"
        else:
            links = ", ".join(f"{a}->{b}" for a, b in sorted(p.links))
        for edge, name in ((p.start_s, "start"), (p.end_s, "end")):
            if t_prev < edge <= t:
                s.add(tick, t, [EVENT_KINDS.index("fault"), -1, k, edge],
                      f"fault: partition {k} {name} ({links})")  # fmt: skip


def process_event(tel: Telemetrist, tick: int, t: float, kind: str, agent: int,
                  scheduled: bool) -> None:  # fmt: skip
    """A robot's brain leaving or joining: crash, restart, pause, resume, gone, back."""
    why = "scheduled" if scheduled else "seen by the plant"
    _events(tel).add(tick, t, [EVENT_KINDS.index(kind), agent, -1, float(scheduled)],
                     f"{kind}: agent {agent} ({why})")  # fmt: skip


def digest(msgs: Iterable[Telemetry]) -> str:
    """sha256 of telemetry messages in order: source, stream, seq, columns, text and the
    arrays' dtypes, shapes and bytes (two runs' telemetry compared; benchmarks, tests)."""
    h = hashlib.sha256()
    for m in msgs:
        h.update(json.dumps([m.source, m.stream, m.seq, list(m.columns), m.text]).encode())
        for a in (m.ticks, m.times, m.values):
            a = np.asarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
