"""Typed, versioned, compact binary messages, and the names of their columns.

Every message travels as ``header | body``. The header is
``magic (2 bytes, b"FM") | version (u8) | kind (u8)``; the body is a fixed
little-endian ``struct`` layout followed, for variable-size messages, by
counts and that many rows. Float64 values are copied bit for bit, so a
lock-step run over the bus equals the in-process run exactly.

Messages are NamedTuples (cheap to build: a run makes one per robot per
tick). They name fields, not control concepts. ``decode`` checks what
arrives (magic, version, kind, exact length, bounded counts, finite numbers)
and :func:`validate` checks it against the run (ids in range, sane ticks), so
a receiver can count and drop garbage instead of crashing.
"""

from __future__ import annotations

import itertools
import math
import operator
import struct
from collections.abc import Iterable, Sequence
from enum import IntEnum
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

MAGIC = b"FM"
VERSION = 6  # 3: SensorReading.walls, NeighbourShare.detour; 4: NeighbourShare.boxed (issue 9);
# 5: SensorReading.applied; 6: NeighbourShare.behind
_HEADER = struct.Struct("<2sBB")

# Column names of the arrays carried by messages (one place, used by every reader).
STATE_COLUMNS = ("x", "y", "p", "theta", "p_dot", "theta_dot", "psi", "psi_dot")
X, Y = 0, 1  # planar position in SensorReading.state; the eq. 2 state follows at [2:]
DETECTION_COLUMNS = ("kind", "id", "x", "y", "radius")
DET_KIND, DET_ID, DET_X, DET_Y, DET_RADIUS = range(5)
RELAY_COLUMNS = ("id", "t", "x", "y", "vx", "vy", "fallen")
REL_ID, REL_T, REL_X, REL_Y, REL_VX, REL_VY, REL_FALLEN = range(7)
WALL_COLUMNS = ("id", "x1", "y1", "x2", "y2", "thickness")  # SensorReading.walls: parts seen
NO_DETOUR = (-1, -1, 0)  # NeighbourShare.detour when the sender is not detouring


class Detected(IntEnum):
    """What a detection row is (``DET_KIND``)."""

    OBSTACLE = 0
    ROBOT = 1  # a robot with a live brain: it avoids you too
    FALLEN_ROBOT = 2  # fallen: an obstacle
    INERT_ROBOT = 3  # upright but without a brain (crashed, paused, firmware holding): an obstacle
    WALL = 4  # a wall segment: the row is its closest point, radius half its thickness


# Bounds that a well-formed message respects (a crafted one cannot make a receiver
# allocate without limit).
MAX_ROWS = 4096
MAX_TEXT = 1 << 20


class Kind(IntEnum):
    SENSOR = 1
    COMMAND = 2
    SHARE = 3
    CONTROL = 4
    TELEMETRY = 5


class MessageError(ValueError):
    """A payload that cannot be accepted; the text says why."""


Row = tuple[float, ...]  # one row of detections (DETECTION_COLUMNS) or relays (RELAY_COLUMNS)


class SensorReading(NamedTuple):
    """Plant -> agent: what robot ``agent_id`` senses at ``tick``.

    ``state`` is [x, y, p, theta, p_dot, theta_dot, psi, psi_dot] (STATE_COLUMNS).
    ``detections`` rows (tuples, DETECTION_COLUMNS) are every object inside the
    robot's detection range (empty between range-sensor scans). ``roster``
    lists ``(agent, joined_tick)`` of every robot with a live brain at this
    tick: the run's membership, decided by the plant, so that the plant and
    every agent agree on who takes part.
    """

    tick: int
    t: float
    agent_id: int
    fallen: bool
    state: tuple[float, ...]
    detections: tuple[Row, ...] = ()
    roster: tuple[tuple[int, int], ...] = ()
    # The parts of the walls the robot senses (rows WALL_COLUMNS: each wall's centre line
    # clipped to the detection range), on the scans that detect them: for the gap search.
    walls: tuple[Row, ...] = ()
    # The wheel torques [C_L, C_R] the robot's motor driver applied over the step that ended
    # at ``tick``, as the drive reports them: the command it held (the last one that arrived,
    # within the torque limit) or the firmware's. A brain whose command was lost, late or
    # overridden learns what drove the robot (agents/agent.py RobotAgent.step).
    applied: tuple[float, float] = (0.0, 0.0)


class WheelCommand(NamedTuple):
    """Agent -> plant: wheel torques [C_L, C_R] (N*m) to hold from ``tick``.

    ``hold`` marks a command without torques (the agent has no reading yet):
    the plant keeps what it applied before, as if nothing had arrived.
    """

    tick: int
    t: float
    agent_id: int
    torques: tuple[float, float]
    hold: bool = False


class NeighbourShare(NamedTuple):
    """Agent -> agent: what a robot tells its neighbours at ``tick``."""

    tick: int
    t: float
    agent_id: int
    position: tuple[float, float]  # [x, y]
    velocity: tuple[float, float]  # [vx, vy]
    detecting: bool  # it sees an obstacle now
    formation: int  # index of the formation it holds
    fallen: bool
    # Its estimate of the virtual navigator [x, y, vx, vy] at t, and whether it
    # knows the target itself (informed) or estimates it from its neighbours.
    target: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    informed: bool = True
    # What the sender knows of the others, relayed for graphs that are not complete:
    # rows (tuples, RELAY_COLUMNS), each as fresh as the sender had it.
    known: tuple[Row, ...] = ()
    # The sender has sensed nothing yet (its readings were lost): the share only says it
    # is there (in lock-step every member shares every protocol tick).
    blind: bool = False
    # (kind, id, side) of the obstacle it is detouring round (side +1: counter-clockwise,
    # -1: clockwise), NO_DETOUR if none: neighbours pass it on the same side.
    detour: tuple[int, int, int] = NO_DETOUR
    # It is pressed between two robots (agents/safe_motion.py squeezed: its filter had to
    # relax the robot barriers, robots push it from opposite sides, one within twice the
    # robot margin): neighbours do not count on it moving away.
    boxed: bool = False
    # Its delay D on the target path's schedule, s (agents/pace.py): it tracks c(t - D).
    behind: float = 0.0


class ControlKind(IntEnum):
    READY = 1  # a process is up and subscribed
    START = 2  # the run begins
    STOP = 3  # the run ends; text says why
    DONE = 4  # a process finished and reports (text holds its typed report as JSON)
    PROGRESS = 5  # the plant reached ``tick`` (for progress displays and the watchdog)
    FAULT = 6  # a scheduled process fault: plant -> launcher asks, launcher -> plant confirms


class Control(NamedTuple):
    """Clock and lifecycle messages between the launcher, plant, agents and recorder."""

    kind: ControlKind
    sender: int  # agent id, or keys.CONTROL_SENDER_IDS for named roles
    tick: int
    text: str = ""


# A text longer than one control message holds goes as parts (:func:`control_parts`): a
# report carries the run's samples and delays, megabytes for a large team or a long run.
PART_CHARS = MAX_TEXT // 4  # characters: at most 4 bytes each in UTF-8
MAX_PARTS = 1024  # a receiver joins at most this many parts into one text (256 Mi characters)


def control_parts(kind: ControlKind, sender: int, text: str) -> list[Control]:
    """``text`` as control messages that each fit :data:`MAX_TEXT`, in order; each one's
    ``tick`` is the number of parts still to come (0: the last, the only one for a short
    text). :class:`ControlParts` joins them."""
    chunks = [text[i : i + PART_CHARS] for i in range(0, len(text), PART_CHARS)] or [""]
    return [Control(kind, sender, len(chunks) - 1 - k, c) for k, c in enumerate(chunks)]


class ControlParts:
    """Joins the parts :func:`control_parts` sent, per sender and kind (messages of one
    publisher arrive in order)."""

    def __init__(self, max_parts: int = MAX_PARTS) -> None:
        self.max_parts = max_parts
        self._open: dict[tuple[int, ControlKind], list[str]] = {}

    def add(self, msg: Control) -> Control | None:
        """The whole message once its last part is in, else None; :class:`MessageError`
        for a text of more than ``max_parts`` parts (what was held of it is dropped)."""
        key = (msg.sender, msg.kind)
        held = self._open.get(key)
        if msg.tick > 0:
            held = self._open.setdefault(key, [])
            held.append(msg.text)
            if len(held) >= self.max_parts:
                del self._open[key]
                raise MessageError(f"a control text of more than {self.max_parts} parts")
            return None
        if held is None:
            return msg
        del self._open[key]
        return msg._replace(text="".join(held) + msg.text)


class Telemetry(NamedTuple):
    """A batch of samples (rows) of one named stream from one source, for dashboards.

    ``columns`` name the ``values`` columns; each row has a ``tick`` and a
    time ``t``. ``seq`` counts the batches a source sent on this stream, so a
    receiver can tell what it missed. ``text`` carries event descriptions
    (one line per row, newline-separated) and may be empty.
    """

    source: str
    stream: str
    seq: int
    columns: tuple[str, ...]
    ticks: np.ndarray  # (n,) int64
    times: np.ndarray  # (n,) float64
    values: np.ndarray  # (n, len(columns)) float64
    text: str = ""


_SENSOR = struct.Struct("<qdiB8d2dIII")
_ROSTER = struct.Struct("<Iq")
_COMMAND = struct.Struct("<qdi2dB")
_SHARE = struct.Struct("<qdi4dBbB4dBBIiibBd")
_CONTROL = struct.Struct("<Biq")
_TELEMETRY = struct.Struct("<IHHHII")

Message = SensorReading | WheelCommand | NeighbourShare | Control | Telemetry


def _rows(a: npt.ArrayLike, width: int) -> np.ndarray:
    return np.ascontiguousarray(a, dtype="<f8").reshape(-1, width)


def _pack_rows(rows: np.ndarray | Sequence[Row], width: int) -> tuple[int, bytes]:
    """(count, bytes) of float64 rows given as tuples (or an array)."""
    if isinstance(rows, np.ndarray):
        a = _rows(rows, width)
        return a.shape[0], a.tobytes()
    n = len(rows)
    if not n:
        return 0, b""
    flat = [v for row in rows for v in row]
    if len(flat) != n * width:
        raise ValueError(f"rows of {width} numbers expected")
    return n, struct.pack(f"<{n * width}d", *flat)


_ROW5 = struct.Struct("<5d")
_ROW6 = struct.Struct("<6d")
_ROW7 = struct.Struct("<7d")

# The header of each kind, made once: a run sends one reading and one command per
# robot per tick, so encode and decode are on the lock-step critical path.
_H_SENSOR = _HEADER.pack(MAGIC, VERSION, Kind.SENSOR)
_H_COMMAND = _HEADER.pack(MAGIC, VERSION, Kind.COMMAND)
_H_SHARE = _HEADER.pack(MAGIC, VERSION, Kind.SHARE)
_COMMAND_BYTES = _HEADER.size + _COMMAND.size
_SENSOR_AT = _HEADER.size + _SENSOR.size  # where the roster starts
_SHARE_AT = _HEADER.size + _SHARE.size  # where the relay rows start

# A run's roster changes a handful of times, and every reading carries it: the bytes
# of each roster seen (encode) and the tuple of each roster's bytes (decode) are kept,
# so a receiver also gets the same tuple object tick after tick.
_ROSTER_CACHE = 256
_roster_bytes: dict[tuple[tuple[int, int], ...], bytes] = {}
_roster_tuples: dict[bytes, tuple[tuple[int, int], ...]] = {}


def _encode_roster(roster: tuple[tuple[int, int], ...]) -> bytes:
    try:
        return _roster_bytes[roster]
    except (KeyError, TypeError):  # TypeError: not hashable (a list)
        pass
    out = b"".join(_ROSTER.pack(a, j) for a, j in roster)
    if isinstance(roster, tuple):
        if len(_roster_bytes) >= _ROSTER_CACHE:
            _roster_bytes.clear()
        _roster_bytes[roster] = out
    return out


def _decode_roster(raw: bytes) -> tuple[tuple[int, int], ...]:
    roster = _roster_tuples.get(raw)
    if roster is None:
        roster = tuple(_ROSTER.iter_unpack(raw))
        if len(_roster_tuples) >= _ROSTER_CACHE:
            _roster_tuples.clear()
        _roster_tuples[raw] = roster
    return roster


def encode(msg: Message) -> bytes:
    """Serialise one message to bytes."""
    if isinstance(msg, SensorReading):
        n_det, det = _pack_rows(msg.detections, 5)
        n_walls, walls = _pack_rows(msg.walls, 6)
        roster = msg.roster
        body = _SENSOR.pack(msg.tick, msg.t, msg.agent_id, msg.fallen, *msg.state, *msg.applied,
                            n_det, len(roster), n_walls)  # fmt: skip
        return _H_SENSOR + body + _encode_roster(roster) + det + walls
    if isinstance(msg, WheelCommand):
        return _H_COMMAND + _COMMAND.pack(msg.tick, msg.t, msg.agent_id, *msg.torques, msg.hold)
    if isinstance(msg, NeighbourShare):
        n_known, known = _pack_rows(msg.known, 7)
        body = _SHARE.pack(
            msg.tick, msg.t, msg.agent_id, *msg.position, *msg.velocity, msg.detecting,
            msg.formation, msg.fallen, *msg.target, msg.informed, msg.blind, n_known, *msg.detour,
            msg.boxed, msg.behind,
        )  # fmt: skip
        return _H_SHARE + body + known
    if isinstance(msg, Control):
        text = msg.text.encode()
        body = _CONTROL.pack(msg.kind, msg.sender, msg.tick)
        return _HEADER.pack(MAGIC, VERSION, Kind.CONTROL) + body + text
    if isinstance(msg, Telemetry):
        source, stream, text = msg.source.encode(), msg.stream.encode(), msg.text.encode()
        cols = "\0".join(msg.columns).encode()
        n = len(msg.ticks)
        values = _rows(msg.values, len(msg.columns)) if msg.columns else np.zeros((n, 0))
        body = _TELEMETRY.pack(msg.seq, len(source), len(stream), len(cols), n, len(text))
        return b"".join(
            [
                _HEADER.pack(MAGIC, VERSION, Kind.TELEMETRY),
                body,
                source,
                stream,
                cols,
                text,
                np.ascontiguousarray(msg.ticks, dtype="<i8").tobytes(),
                np.ascontiguousarray(msg.times, dtype="<f8").tobytes(),
                values.tobytes(),
            ]
        )
    raise TypeError(f"cannot encode {type(msg).__name__}")


_isfinite = math.isfinite
_chain = itertools.chain.from_iterable
_first = operator.itemgetter(REL_ID)
_robot_ids: dict[int, frozenset[float]] = {}  # validate: team size -> its relay ids


def _finite(values: Iterable[float], what: str) -> None:
    if not all(map(_isfinite, values)):
        raise MessageError(f"non-finite value in {what}")


def _unpack(layout: struct.Struct, payload: bytes, what: str) -> tuple:
    end = _HEADER.size + layout.size
    if len(payload) < end:
        raise MessageError(f"{what} truncated: {len(payload)} bytes, need {end}")
    return layout.unpack_from(payload, _HEADER.size)


def _float_rows(
    payload: bytes, offset: int, n: int, layout: struct.Struct, what: str
) -> tuple[Row, ...]:
    rows = tuple(layout.iter_unpack(payload[offset : offset + n * layout.size]))
    # One pass over every value, in C (a share carries a row per robot of the team): a sum
    # is finite unless a value is not, or finite values overflow it (then each is checked).
    if not _isfinite(sum(_chain(rows))) and not all(map(_isfinite, _chain(rows))):
        raise MessageError(f"non-finite value in {what}")
    return rows


def decode(payload: bytes) -> Message:
    """Parse bytes into a message, or raise :class:`MessageError` saying why."""
    payload = bytes(payload)
    head = payload[: _HEADER.size]
    # The three tick messages first, by their whole header (one comparison each).
    if head == _H_COMMAND:
        return _decode_command(payload)
    if head == _H_SENSOR:
        return _decode_sensor(payload)
    if head == _H_SHARE:
        return _decode_share(payload)
    if len(payload) < _HEADER.size:
        raise MessageError(f"too short for a header: {len(payload)} bytes")
    magic, version, kind = _HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise MessageError(f"bad magic {magic!r}")
    if version != VERSION:
        raise MessageError(f"unsupported version {version} (expected {VERSION})")
    if kind == Kind.CONTROL:
        ckind, sender, tick = _unpack(_CONTROL, payload, "control")
        if len(payload) - _HEADER.size - _CONTROL.size > MAX_TEXT:
            raise MessageError("control text too long")
        try:
            ckind = ControlKind(ckind)
            text = payload[_HEADER.size + _CONTROL.size :].decode()
        except (ValueError, UnicodeDecodeError) as exc:
            raise MessageError(f"bad control message: {exc}") from None
        return Control(ckind, sender, tick, text)
    if kind == Kind.TELEMETRY:
        return _decode_telemetry(payload)
    raise MessageError(f"unknown message kind {kind}")


def _decode_sensor(payload: bytes) -> SensorReading:
    f = _unpack(_SENSOR, payload, "sensor reading")
    tick, t, agent_id, fallen = f[0], f[1], f[2], f[3]
    state, applied, n_det, n_roster, n_walls = f[4:12], f[12:14], f[14], f[15], f[16]
    if n_det > MAX_ROWS or n_roster > MAX_ROWS or n_walls > MAX_ROWS:
        raise MessageError(
            f"sensor reading with {n_det} detections, {n_roster} members, {n_walls} walls"
        )
    det_at = _SENSOR_AT + _ROSTER.size * n_roster
    walls_at = det_at + 40 * n_det
    if len(payload) != walls_at + 48 * n_walls:
        raise MessageError(
            f"sensor reading holds {len(payload) - _SENSOR_AT} bytes for {n_det} detections, "
            f"{n_roster} members and {n_walls} walls"
        )
    if not (_isfinite(t) and all(map(_isfinite, state)) and all(map(_isfinite, applied))):
        raise MessageError("non-finite value in sensor reading")
    roster = _decode_roster(payload[_SENSOR_AT:det_at]) if n_roster else ()
    det = _float_rows(payload, det_at, n_det, _ROW5, "sensor detections") if n_det else ()
    walls = _float_rows(payload, walls_at, n_walls, _ROW6, "sensor walls") if n_walls else ()
    return SensorReading(tick, t, agent_id, fallen != 0, state, det, roster, walls, applied)


def _decode_command(payload: bytes) -> WheelCommand:
    if len(payload) != _COMMAND_BYTES:
        raise MessageError(f"wheel command has {len(payload)} bytes")
    tick, t, agent_id, cl, cr, hold = _COMMAND.unpack_from(payload, _HEADER.size)
    if not (_isfinite(t) and _isfinite(cl) and _isfinite(cr)):
        raise MessageError("non-finite value in wheel command")
    return WheelCommand(tick, t, agent_id, (cl, cr), hold != 0)


def _decode_share(payload: bytes) -> NeighbourShare:
    f = _unpack(_SHARE, payload, "neighbour share")
    (tick, t, agent_id, x, y, vx, vy, det, form, fallen, tx, ty, tvx, tvy, informed, blind, n,
     d_kind, d_id, d_side, boxed, behind) = f  # fmt: skip
    if n > MAX_ROWS:
        raise MessageError(f"neighbour share with {n} relay rows")
    if len(payload) != _SHARE_AT + 56 * n:
        raise MessageError(f"neighbour share holds {len(payload) - _SHARE_AT} bytes for {n} rows")
    _finite((t, x, y, vx, vy, tx, ty, tvx, tvy, behind), "neighbour share")
    known = _float_rows(payload, _SHARE_AT, n, _ROW7, "neighbour share relay") if n else ()
    return NeighbourShare(
        tick, t, agent_id, (x, y), (vx, vy), det != 0, form, fallen != 0,
        (tx, ty, tvx, tvy), informed != 0, known, blind != 0, (d_kind, d_id, d_side),
        boxed != 0, behind,
    )  # fmt: skip


def _decode_telemetry(payload: bytes) -> Telemetry:
    seq, ls, lst, lc, n, lt = _unpack(_TELEMETRY, payload, "telemetry")
    pos = _HEADER.size + _TELEMETRY.size
    try:
        source = payload[pos : pos + ls].decode()
        stream = payload[pos + ls : pos + ls + lst].decode()
        cols_raw = payload[pos + ls + lst : pos + ls + lst + lc].decode()
        text = payload[pos + ls + lst + lc : pos + ls + lst + lc + lt].decode()
    except UnicodeDecodeError as exc:
        raise MessageError(f"telemetry text is not UTF-8: {exc}") from None
    columns = tuple(cols_raw.split("\0")) if cols_raw else ()
    pos += ls + lst + lc + lt
    need = pos + 8 * n * (2 + len(columns))
    if len(payload) != need:
        raise MessageError(f"telemetry holds {len(payload)} bytes, expected {need}")
    ticks = np.frombuffer(payload, dtype="<i8", count=n, offset=pos).astype(np.int64)
    times = np.frombuffer(payload, dtype="<f8", count=n, offset=pos + 8 * n).astype(float)
    values = np.frombuffer(payload, dtype="<f8", offset=pos + 16 * n).reshape(n, len(columns))
    if not np.all(np.isfinite(times)):
        raise MessageError("non-finite value in telemetry times")
    return Telemetry(source, stream, seq, columns, ticks, times, values.astype(float), text)


_KINDS = frozenset(float(k) for k in Detected)
_TICKED = (SensorReading, WheelCommand, NeighbourShare)
_valid_rosters: dict[tuple[tuple[int, int], ...], tuple[int, int]] = {}


class RunBounds(NamedTuple):
    """What a message of a run must respect to be used: its team size and length."""

    n_agents: int
    ticks: int


def validate(msg: Message, bounds: RunBounds) -> None:
    """Raise :class:`MessageError` if ``msg`` cannot belong to the run ``bounds`` describes.

    Ids in range, ticks within the run (one tick of slack at the end), relay
    and roster rows naming real robots: a crafted message that passes
    :func:`decode` must still not reach an index or a control loop it could
    break.
    """
    n, ticks = bounds
    if isinstance(msg, _TICKED):
        if not 0 <= msg.agent_id < n:
            raise MessageError(f"agent id {msg.agent_id} outside 0..{n - 1}")
        if not 0 <= msg.tick <= ticks:
            raise MessageError(f"tick {msg.tick} outside 0..{ticks}")
    if isinstance(msg, SensorReading):
        _validate_reading(msg, bounds)
    elif isinstance(msg, NeighbourShare):
        _validate_share(msg, n)


def _validate_reading(msg: SensorReading, bounds: RunBounds) -> None:
    n, ticks = bounds
    roster = msg.roster
    # The same roster tick after tick: checked once per run (tuples only: hashable).
    if not (isinstance(roster, tuple) and _valid_rosters.get(roster) == bounds):
        for agent, joined in roster:
            if not 0 <= agent < n or not 0 <= joined <= ticks:
                raise MessageError(f"roster row ({agent}, {joined}) outside the run")
        if isinstance(roster, tuple):
            if len(_valid_rosters) >= _ROSTER_CACHE:
                _valid_rosters.clear()
            _valid_rosters[roster] = bounds
    for row in msg.detections:
        if row[DET_KIND] not in _KINDS:
            raise MessageError(f"detection of an unknown kind {row[DET_KIND]!r}")


def _validate_share(msg: NeighbourShare, n: int) -> None:
    if len(msg.known) > n:
        raise MessageError(f"{len(msg.known)} relay rows for a team of {n}")
    ids = _robot_ids.get(n)
    if ids is None:  # the ids 0.0 .. n - 1 as a relay row holds them (float64)
        ids = _robot_ids[n] = frozenset(float(k) for k in range(n))
    if not ids.issuperset(map(_first, msg.known)):  # one pass in C: a row per robot
        for row in msg.known:
            k = row[REL_ID]
            if k not in ids:
                raise MessageError(f"relay row naming a robot outside 0..{n - 1}: {k!r}")
    if msg.formation < 0:
        raise MessageError(f"formation index {msg.formation}")
    if msg.detour[2] not in (-1, 0, 1):
        raise MessageError(f"detour side {msg.detour[2]!r}")
    if not 0.0 <= msg.behind <= max(msg.t, 0.0) * (1.0 + 1e-12) + 1e-9:
        raise MessageError(f"schedule delay {msg.behind!r} s outside 0..t = {msg.t!r} s")
