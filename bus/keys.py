"""Zenoh key expressions, defined once.

Every key lives under ``formation/<run>/`` so two runs on one machine (or two
test cases in one process) never see each other's traffic::

    formation/<run>/sensor/<agent>      plant -> agent ``agent``
    formation/<run>/command/<agent>     agent -> plant
    formation/<run>/share/<agent>       agent -> its neighbours
    formation/<run>/control/<sender>    lifecycle (READY/START/STOP/DONE)
    formation/<run>/telemetry/<sender>  best-effort monitoring data
    formation/<run>/alive/<role>        liveliness tokens ("plant", "agent/0", ...)

An id segment is an agent number (``0``, ``1``, ...) or a name such as
``plant``, ``launcher`` or ``recorder``. :func:`parse` turns a concrete key
back into ``(run, channel, sender)``, with agent ids as ``int``.
"""

from __future__ import annotations

import re
import secrets
import time
from dataclasses import dataclass
from enum import StrEnum

ROOT = "formation"
PLANT = "plant"
LAUNCHER = "launcher"
RECORDER = "recorder"

# Control.sender is an int on the wire; these names are its key-side spelling.
CONTROL_SENDER_IDS: dict[str, int] = {PLANT: -1, LAUNCHER: -2, RECORDER: -3}

Id = int | str

_RUN_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_NAME_RE = re.compile(r"[a-z][a-z0-9_-]{0,31}")


class BusKeyError(ValueError):
    """A run id, sender id or key that does not fit the namespace."""


class Channel(StrEnum):
    """The kinds of traffic; each has its own key segment."""

    SENSOR = "sensor"
    COMMAND = "command"
    SHARE = "share"
    CONTROL = "control"
    TELEMETRY = "telemetry"
    ALIVE = "alive"


@dataclass(frozen=True, slots=True)
class KeyInfo:
    """What a concrete key says: which run, which channel, who sent it."""

    run: str
    channel: Channel
    sender: Id  # int for agents; str for named roles ("agent/0" for ALIVE)


def new_run_id() -> str:
    """A fresh run id: sortable UTC time plus random bits, safe as a key chunk."""
    return time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + secrets.token_hex(3)


def check_run(run: str) -> str:
    """Return ``run`` if it is a valid run id, else raise :class:`BusKeyError`."""
    if not isinstance(run, str) or not _RUN_RE.fullmatch(run):
        raise BusKeyError(f"run id must match {_RUN_RE.pattern}, got {run!r}")
    return run


def id_segment(who: Id) -> str:
    """Spell an agent number or role name as one key chunk."""
    if isinstance(who, bool):
        raise BusKeyError(f"id must be an int >= 0 or a name, got {who!r}")
    if isinstance(who, int):
        if who < 0:
            raise BusKeyError(f"agent id must be >= 0, got {who}")
        return str(who)
    if isinstance(who, str) and _NAME_RE.fullmatch(who):
        return who
    raise BusKeyError(f"id must be an int >= 0 or match {_NAME_RE.pattern}, got {who!r}")


def parse_id(segment: str) -> Id:
    """Inverse of :func:`id_segment`: digits become an int, names stay str."""
    if segment.isdigit() and segment.isascii():
        return int(segment)
    if _NAME_RE.fullmatch(segment):
        return segment
    raise BusKeyError(f"not an id: {segment!r}")


def _key(run: str, channel: Channel, tail: str) -> str:
    return f"{ROOT}/{check_run(run)}/{channel.value}/{tail}"


def sensor(run: str, agent: int) -> str:
    """Plant -> agent ``agent``: its sensor reading."""
    return _key(run, Channel.SENSOR, id_segment(agent))


def command(run: str, agent: int) -> str:
    """Agent ``agent`` -> plant: its wheel command."""
    return _key(run, Channel.COMMAND, id_segment(agent))


def share(run: str, agent: int) -> str:
    """Agent ``agent`` -> neighbours: what it shares."""
    return _key(run, Channel.SHARE, id_segment(agent))


def control(run: str, sender: Id) -> str:
    """Lifecycle messages sent by ``sender`` (agent id, "plant", "launcher")."""
    return _key(run, Channel.CONTROL, id_segment(sender))


def telemetry(run: str, sender: Id) -> str:
    """Best-effort monitoring data from ``sender``."""
    return _key(run, Channel.TELEMETRY, id_segment(sender))


def agent_role(agent: int) -> str:
    """The liveliness role of agent ``agent``: ``"agent/<n>"``."""
    return f"agent/{id_segment(agent)}"


def check_role(role: str) -> str:
    """Return ``role`` if it is a name or ``agent/<n>``, else raise."""
    parts = role.split("/") if isinstance(role, str) else [None]
    if len(parts) == 1 and isinstance(parts[0], str) and _NAME_RE.fullmatch(parts[0]):
        return role
    if len(parts) == 2 and parts[0] == "agent" and parts[1].isdigit():
        return role
    raise BusKeyError(f"role must be a name or 'agent/<n>', got {role!r}")


def alive(run: str, role: str) -> str:
    """Liveliness token key for ``role`` ("plant", "agent/0", "recorder", ...)."""
    return _key(run, Channel.ALIVE, check_role(role))


def any_of(run: str, channel: Channel) -> str:
    """Wildcard matching every sender on ``channel`` in ``run``."""
    # Roles under ALIVE can hold a slash ("agent/0"), so that one needs "**".
    return _key(run, channel, "**" if channel is Channel.ALIVE else "*")


def any_sensor(run: str) -> str:
    """All sensor readings of the run (a recorder's view)."""
    return any_of(run, Channel.SENSOR)


def any_command(run: str) -> str:
    """All wheel commands of the run (what the plant subscribes to)."""
    return any_of(run, Channel.COMMAND)


def any_share(run: str) -> str:
    """All neighbour shares of the run."""
    return any_of(run, Channel.SHARE)


def any_control(run: str) -> str:
    """All control messages of the run."""
    return any_of(run, Channel.CONTROL)


def any_telemetry(run: str) -> str:
    """All telemetry of the run."""
    return any_of(run, Channel.TELEMETRY)


def any_alive(run: str) -> str:
    """All liveliness tokens of the run."""
    return any_of(run, Channel.ALIVE)


def everything(run: str) -> str:
    """Every key of the run (for a spy or recorder)."""
    return f"{ROOT}/{check_run(run)}/**"


def parse(key: str) -> KeyInfo:
    """Split a concrete key into run, channel and sender; raise :class:`BusKeyError`."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise BusKeyError(f"not a {ROOT}/<run>/<channel>/<id> key: {key!r}")
    _, run, chan, *tail = parts
    check_run(run)
    try:
        channel = Channel(chan)
    except ValueError:
        raise BusKeyError(f"unknown channel {chan!r} in key {key!r}") from None
    if channel is Channel.ALIVE:
        return KeyInfo(run, channel, check_role("/".join(tail)))
    if len(tail) != 1:
        raise BusKeyError(f"expected one id after {chan!r} in key {key!r}")
    return KeyInfo(run, channel, parse_id(tail[0]))


def sender_of(key: str) -> Id:
    """The sender id a concrete key names (agent ids as int)."""
    return parse(key).sender


def control_sender_id(sender: Id) -> int:
    """The int a :class:`bus.messages.Control` from ``sender`` carries."""
    if isinstance(sender, int):
        return sender
    if sender in CONTROL_SENDER_IDS:
        return CONTROL_SENDER_IDS[sender]
    raise BusKeyError(f"no control sender number for {sender!r}")
