"""Typed, versioned, compact binary messages.

Every message travels as ``header | body``. The header is
``magic (2 bytes, b"FM") | version (u8) | kind (u8)``; the body is a fixed
little-endian ``struct`` layout followed, for variable-size messages, by a
count and that many float64 rows. Float64 values are copied bit for bit, so a
lock-step run over the bus equals the in-process run exactly.

These records are plain data: they name fields, not control concepts, and
``decode`` checks what arrives (magic, version, kind, length, finite numbers)
so a receiver can count and drop garbage instead of crashing.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

MAGIC = b"FM"
VERSION = 1
_HEADER = struct.Struct("<2sBB")


class Kind(IntEnum):
    SENSOR = 1
    COMMAND = 2
    SHARE = 3
    CONTROL = 4
    TELEMETRY = 5


class MessageError(ValueError):
    """A payload that cannot be accepted; the text says why."""


@dataclass(frozen=True, slots=True)
class SensorReading:
    """Plant -> agent: what robot ``agent_id`` senses at ``tick``.

    ``state`` is [x, y, p, theta, p_dot, theta_dot, psi, psi_dot].
    ``detections`` rows are [kind, id, x, y, radius] of every object inside the
    robot's detection range (kind 0: obstacle, 1: robot, 2: fallen robot).
    """

    tick: int
    t: float
    agent_id: int
    fallen: bool
    state: np.ndarray
    detections: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """Agent -> plant: wheel torques [C_L, C_R] (N*m) to hold from ``tick``."""

    tick: int
    t: float
    agent_id: int
    torques: np.ndarray


@dataclass(frozen=True, slots=True)
class NeighbourShare:
    """Agent -> agent: what a robot tells its neighbours at ``tick``."""

    tick: int
    t: float
    agent_id: int
    position: np.ndarray  # [x, y]
    velocity: np.ndarray  # [vx, vy]
    detecting: bool  # it sees an obstacle now
    formation: int  # index of the formation it holds
    fallen: bool
    # What the sender knows of the others, relayed for graphs that are not complete:
    # rows [id, t, x, y, vx, vy, fallen], each as fresh as the sender had it.
    known: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))


class ControlKind(IntEnum):
    READY = 1  # a process is up and subscribed
    START = 2  # the run begins
    STOP = 3  # the run ends; text says why
    DONE = 4  # a process finished and reports (text holds JSON)
    PROGRESS = 5  # the plant reached ``tick`` (for progress displays)


@dataclass(frozen=True, slots=True)
class Control:
    """Clock and lifecycle messages between the launcher, plant and agents."""

    kind: ControlKind
    sender: int  # agent id, or -1 for the plant, -2 for the launcher
    tick: int
    text: str = ""


@dataclass(frozen=True, slots=True)
class Telemetry:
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


_SENSOR = struct.Struct("<qdiB8dI")
_COMMAND = struct.Struct("<qdi2d")
_SHARE = struct.Struct("<qdi4dBbBI")
_CONTROL = struct.Struct("<Biq")
_TELEMETRY = struct.Struct("<IHHHII")

Message = SensorReading | WheelCommand | NeighbourShare | Control | Telemetry


def encode(msg: Message) -> bytes:
    """Serialise one message to bytes."""
    if isinstance(msg, SensorReading):
        det = np.ascontiguousarray(msg.detections, dtype="<f8").reshape(-1, 5)
        body = _SENSOR.pack(msg.tick, msg.t, msg.agent_id, msg.fallen, *msg.state, det.shape[0])
        return _HEADER.pack(MAGIC, VERSION, Kind.SENSOR) + body + det.tobytes()
    if isinstance(msg, WheelCommand):
        body = _COMMAND.pack(msg.tick, msg.t, msg.agent_id, *msg.torques)
        return _HEADER.pack(MAGIC, VERSION, Kind.COMMAND) + body
    if isinstance(msg, NeighbourShare):
        body = _SHARE.pack(
            msg.tick,
            msg.t,
            msg.agent_id,
            *msg.position,
            *msg.velocity,
            msg.detecting,
            msg.formation,
            msg.fallen,
            len(msg.known),
        )
        known = np.ascontiguousarray(msg.known, dtype="<f8").reshape(-1, 7)
        return _HEADER.pack(MAGIC, VERSION, Kind.SHARE) + body + known.tobytes()
    if isinstance(msg, Control):
        text = msg.text.encode()
        body = _CONTROL.pack(msg.kind, msg.sender, msg.tick)
        return _HEADER.pack(MAGIC, VERSION, Kind.CONTROL) + body + text
    if isinstance(msg, Telemetry):
        source, stream, text = msg.source.encode(), msg.stream.encode(), msg.text.encode()
        cols = "\0".join(msg.columns).encode()
        n = len(msg.ticks)
        values = np.ascontiguousarray(msg.values, dtype="<f8").reshape(n, len(msg.columns))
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


def _finite(values, what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"non-finite value in {what}")


def _unpack(layout: struct.Struct, payload: bytes, what: str) -> tuple:
    end = _HEADER.size + layout.size
    if len(payload) < end:
        raise MessageError(f"{what} truncated: {len(payload)} bytes, need {end}")
    return layout.unpack_from(payload, _HEADER.size)


def decode(payload: bytes) -> Message:
    """Parse bytes into a message, or raise :class:`MessageError` saying why."""
    payload = bytes(payload)
    if len(payload) < _HEADER.size:
        raise MessageError(f"too short for a header: {len(payload)} bytes")
    magic, version, kind = _HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise MessageError(f"bad magic {magic!r}")
    if version != VERSION:
        raise MessageError(f"unsupported version {version} (expected {VERSION})")
    if kind == Kind.SENSOR:
        fields = _unpack(_SENSOR, payload, "sensor reading")
        tick, t, agent_id, fallen, *state, n = fields
        start = _HEADER.size + _SENSOR.size
        if len(payload) != start + 40 * n:
            raise MessageError(
                f"sensor reading holds {len(payload) - start} bytes for {n} detections"
            )
        det = np.frombuffer(payload, dtype="<f8", offset=start).reshape(n, 5).astype(float)
        _finite([t, *state], "sensor reading")
        _finite(det.ravel(), "sensor detections")
        return SensorReading(tick, t, agent_id, bool(fallen), np.array(state), det)
    if kind == Kind.COMMAND:
        if len(payload) != _HEADER.size + _COMMAND.size:
            raise MessageError(f"wheel command has {len(payload)} bytes")
        tick, t, agent_id, cl, cr = _unpack(_COMMAND, payload, "wheel command")
        _finite([t, cl, cr], "wheel command")
        return WheelCommand(tick, t, agent_id, np.array([cl, cr]))
    if kind == Kind.SHARE:
        fields_ = _unpack(_SHARE, payload, "neighbour share")
        tick, t, agent_id, x, y, vx, vy, det, form, fallen, n = fields_
        start = _HEADER.size + _SHARE.size
        if len(payload) != start + 56 * n:
            raise MessageError(f"neighbour share holds {len(payload) - start} bytes for {n} rows")
        known = np.frombuffer(payload, dtype="<f8", offset=start).reshape(n, 7).astype(float)
        _finite([t, x, y, vx, vy], "neighbour share")
        _finite(known.ravel(), "neighbour share relay")
        return NeighbourShare(
            tick, t, agent_id, np.array([x, y]), np.array([vx, vy]), bool(det), form,
            bool(fallen), known,
        )  # fmt: skip
    if kind == Kind.CONTROL:
        ckind, sender, tick = _unpack(_CONTROL, payload, "control")
        try:
            ckind = ControlKind(ckind)
            text = payload[_HEADER.size + _CONTROL.size :].decode()
        except (ValueError, UnicodeDecodeError) as exc:
            raise MessageError(f"bad control message: {exc}") from None
        return Control(ckind, sender, tick, text)
    if kind == Kind.TELEMETRY:
        return _decode_telemetry(payload)
    raise MessageError(f"unknown message kind {kind}")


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
