"""Typed reports between processes: what the plant and each agent send the launcher when done.

A process's DONE control message carries one of these as JSON. ``from_json``
validates everything it reads (types, shapes, team size), so a malformed or
forged report is refused with :class:`ReportError` naming what is wrong, and
the launcher can count it and end the run with a clear account instead of a
traceback.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from formation.history import AgentSample, PlantSample
from plant.interface import Event, WorldStats


class ReportError(ValueError):
    """A report that cannot be used; the text says what is wrong."""


def _need(d: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ReportError(f"{where}: missing {key!r}")
    v = d[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if isinstance(v, bool) and bool not in kinds or not isinstance(v, kinds):
        raise ReportError(f"{where}: {key} must be {kind}, got {type(v).__name__}")
    return v


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _inf(v: float | None) -> float:
    return math.inf if v is None else float(v)


def _array(value: Any, shape: tuple[int | None, ...], where: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ReportError(f"{where}: not an array of numbers") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise ReportError(f"{where}: shape {a.shape}, expected {shape}")
    return a


@dataclass
class PlantReport:
    """The plant's account of a run."""

    ticks: int
    sim_time: float
    wall_time: float
    final_states: np.ndarray  # (n, 8)
    stats: WorldStats
    samples: list[PlantSample]
    links: dict[str, dict]  # command links, measured here
    delays: dict[str, list[float]]
    deadline_misses: dict[int, int]
    membership: list[dict]
    firmware_takeovers: int
    fault_seed: int
    motion: dict[str, list[float]] = field(default_factory=dict)  # per robot: tilt, torque
    receive: dict[str, dict] = field(default_factory=dict)  # per subscription: counters
    telemetry_sent: dict = field(default_factory=dict)
    code: str = ""  # what the process ran (formation.compiled.status); "" in process
    role: str = "plant"

    def to_json(self) -> str:
        st = self.stats
        return json.dumps({
            "role": "plant", "ticks": self.ticks, "sim_time": self.sim_time,
            "wall_time": self.wall_time, "final_states": self.final_states.tolist(),
            "stats": {"collisions": st.collisions, "falls": st.falls,
                      "min_clearance": _num(st.min_clearance),
                      "min_clearance_obstacle": _num(st.min_clearance_obstacle),
                      "min_clearance_robot": _num(st.min_clearance_robot),
                      "events": [asdict(e) for e in st.events]},
            "samples": [[s.tick, s.t, s.positions.tolist(), s.headings.tolist(), s.tilt.tolist()]
                        for s in self.samples],
            "links": self.links, "delays": self.delays,
            "deadline_misses": {str(k): v for k, v in self.deadline_misses.items()},
            "membership": self.membership, "firmware_takeovers": self.firmware_takeovers,
            "fault_seed": self.fault_seed, "motion": self.motion, "receive": self.receive,
            "telemetry_sent": self.telemetry_sent, "code": self.code,
        })  # fmt: skip

    @classmethod
    def from_json(cls, text: str, n_agents: int) -> PlantReport:
        with _refusing("plant report"):
            return cls._from_json(text, n_agents)

    @classmethod
    def _from_json(cls, text: str, n_agents: int) -> PlantReport:
        w = "plant report"
        d = _loads(text, w)
        n = n_agents
        st = _need(d, "stats", dict, w)
        events = []
        for e in _need(st, "events", list, w):
            try:
                events.append(Event(**e))
            except TypeError as exc:
                raise ReportError(f"{w}: bad event: {exc}") from None
        stats = WorldStats(
            collisions=_need(st, "collisions", int, w), falls=_need(st, "falls", int, w),
            min_clearance=_inf(st.get("min_clearance")),
            min_clearance_obstacle=_inf(st.get("min_clearance_obstacle")),
            min_clearance_robot=_inf(st.get("min_clearance_robot")), events=events,
        )  # fmt: skip
        samples = []
        for row in _need(d, "samples", list, w):
            if not (isinstance(row, list) and len(row) == 5):
                raise ReportError(f"{w}: bad sample row")
            samples.append(PlantSample(int(row[0]), float(row[1]), _array(row[2], (n, 2), w),
                                       _array(row[3], (n,), w), _array(row[4], (n,), w)))  # fmt: skip
        return cls(
            ticks=_need(d, "ticks", int, w),
            sim_time=_need(d, "sim_time", float, w),
            wall_time=_need(d, "wall_time", float, w),
            final_states=_array(_need(d, "final_states", list, w), (n, 8), w),
            stats=stats,
            samples=samples,
            links=_links(_need(d, "links", dict, w), w),
            delays=_delays(_need(d, "delays", dict, w), w),
            deadline_misses={
                int(k): int(v) for k, v in _need(d, "deadline_misses", dict, w).items()
            },
            membership=_membership(_need(d, "membership", list, w), n_agents, w),
            firmware_takeovers=_need(d, "firmware_takeovers", int, w),
            fault_seed=_need(d, "fault_seed", int, w),
            motion=_motion(d.get("motion", {}), n_agents, w),
            receive=_receive(d.get("receive", {}), w),
            telemetry_sent=_stream_counts(d.get("telemetry_sent", {}), w),
            code=_code(d, w),
        )


@dataclass
class AgentReport:
    """One agent process's (one incarnation's) account of a run."""

    agent: int
    incarnation: int
    joined_tick: int
    samples: list[AgentSample]
    switches: list[tuple[float, int, int]]
    links: dict[str, dict]  # sensor and share links, measured here
    delays: dict[str, list[float]]
    counters: dict[str, int]
    receive: dict[str, dict] = field(default_factory=dict)
    telemetry_sent: dict = field(default_factory=dict)
    code: str = ""  # what the process ran (formation.compiled.status); "" in process

    @property
    def role(self) -> str:
        return f"agent/{self.agent}"

    def to_json(self) -> str:
        return json.dumps({
            "role": self.role, "agent": self.agent, "incarnation": self.incarnation,
            "joined_tick": self.joined_tick,
            "samples": [sample_row(s) for s in self.samples],
            "switches": [list(s) for s in self.switches], "links": self.links,
            "delays": self.delays, "counters": self.counters, "receive": self.receive,
            "telemetry_sent": self.telemetry_sent, "code": self.code,
        })  # fmt: skip

    @classmethod
    def from_json(cls, text: str, n_agents: int) -> AgentReport:
        with _refusing("agent report"):
            return cls._from_json(text, n_agents)

    @classmethod
    def _from_json(cls, text: str, n_agents: int) -> AgentReport:
        w = "agent report"
        d = _loads(text, w)
        agent = _need(d, "agent", int, w)
        if not 0 <= agent < n_agents:
            raise ReportError(f"{w}: agent {agent} outside 0..{n_agents - 1}")
        samples = []
        for row in _need(d, "samples", list, w):
            samples.append(sample_from_row(row, w))
        switches = []
        for s in _need(d, "switches", list, w):
            if not (isinstance(s, list) and len(s) == 3):
                raise ReportError(f"{w}: bad switch")
            switches.append((float(s[0]), int(s[1]), int(s[2])))
        counters = _need(d, "counters", dict, w)
        if not all(isinstance(v, int) for v in counters.values()):
            raise ReportError(f"{w}: counters must be integers")
        return cls(
            agent=agent,
            incarnation=_need(d, "incarnation", int, w),
            joined_tick=_need(d, "joined_tick", int, w),
            samples=samples,
            switches=switches,
            links=_links(_need(d, "links", dict, w), w),
            delays=_delays(_need(d, "delays", dict, w), w),
            counters=counters,
            receive=_receive(d.get("receive", {}), w),
            telemetry_sent=_stream_counts(d.get("telemetry_sent", {}), w),
            code=_code(d, w),
        )


def _code(d: dict, where: str) -> str:
    """What the process ran (``formation.compiled.status``); "" from a report without it."""
    code = d.get("code", "")
    if not isinstance(code, str):
        raise ReportError(f"{where}: code must be a string")
    return code


def sample_row(s: AgentSample) -> list:
    """An :class:`AgentSample` as its JSON row [tick, t, offset, formation, team, fallen,
    relaxed, boxed, giving_way, behind] (a NaN offset as null)."""
    return [s.tick, s.t, [_num(v) for v in s.offset], s.formation, s.team, s.fallen, s.relaxed,
            s.boxed, s.giving_way, s.behind]  # fmt: skip


def _behind(v: Any) -> float:
    """AgentSample.behind from its row: a finite delay >= 0 (a ValueError otherwise)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"schedule delay {v!r}")
    d = float(v)  # an int too large for a float raises OverflowError: refused by the caller
    if not (math.isfinite(d) and d >= 0.0):
        raise ValueError(f"schedule delay {v!r}")
    return d


def sample_from_row(row: Any, where: str) -> AgentSample:
    """An :class:`AgentSample` from its JSON row (:func:`sample_row`)."""
    if not (isinstance(row, list) and len(row) == 10 and isinstance(row[2], list)
            and len(row[2]) == 2 and row[6] in (0, 1, 2)):  # fmt: skip
        raise ReportError(f"{where}: bad sample row")
    try:
        ox, oy = (math.nan if v is None else float(v) for v in row[2])
        return AgentSample(int(row[0]), float(row[1]), (ox, oy), int(row[3]), int(row[4]),
                           bool(row[5]), int(row[6]), bool(row[7]), bool(row[8]),
                           _behind(row[9]))  # fmt: skip
    except (TypeError, ValueError):
        raise ReportError(f"{where}: bad sample row") from None


def parse_report(text: str, n_agents: int) -> PlantReport | AgentReport:
    """A DONE text as the report it claims to be."""
    d = _loads(text, "report")
    role = d.get("role") if isinstance(d, dict) else None
    if role == "plant":
        return PlantReport.from_json(text, n_agents)
    if isinstance(role, str) and role.startswith("agent/"):
        return AgentReport.from_json(text, n_agents)
    raise ReportError(f"report of an unknown role {role!r}")


def _motion(d: Any, n: int, where: str) -> dict[str, list[float]]:
    if not isinstance(d, dict):
        raise ReportError(f"{where}: motion must be a table")
    out = {}
    for key in ("tilt_max_rad", "torque_rms_nm"):
        if key in d:
            out[key] = _array(d[key], (n,), where).tolist()
    return out


@contextlib.contextmanager
def _refusing(where: str) -> Iterator[None]:
    """A value of the wrong type deep inside a report (``int("x")``) is a ReportError too."""
    try:
        yield
    except ReportError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, ArithmeticError) as exc:
        raise ReportError(f"{where}: {type(exc).__name__}: {exc}") from None


def _membership(events: list, n: int, where: str) -> list[dict]:
    """Membership events: ``{"tick", "t", "kind", "agent", "scheduled"}`` each."""
    for e in events:
        if not (isinstance(e, dict) and isinstance(e.get("tick"), int)
                and isinstance(e.get("t"), int | float) and isinstance(e.get("kind"), str)
                and isinstance(e.get("agent"), int) and 0 <= e["agent"] < n):  # fmt: skip
            raise ReportError(f"{where}: bad membership event {e!r}")
    return events


def _receive(d: Any, where: str) -> dict[str, dict]:
    """What each subscription received: ``{key: {counter: value}}``."""
    if not (isinstance(d, dict) and all(isinstance(v, dict) for v in d.values())):
        raise ReportError(f"{where}: receive must be a table of tables")
    return d


def _stream_counts(d: Any, where: str) -> dict[str, dict[str, int]]:
    """Telemetry sent: ``{stream: {"batches": int, "rows": int}}`` (what the recorder checks)."""

    def count(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    if not (isinstance(d, dict) and all(
        isinstance(c, dict) and count(c.get("batches")) and count(c.get("rows"))
        for c in d.values()
    )):  # fmt: skip
        raise ReportError(f"{where}: telemetry_sent must be {{stream: {{batches, rows}}}}")
    return d


def _loads(text: str, where: str) -> dict:
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, TypeError) as exc:
        raise ReportError(f"{where}: not JSON ({exc})") from None
    if not isinstance(d, dict):
        raise ReportError(f"{where}: not a JSON object")
    return d


_LINK_COUNTS = ("sent", "delivered", "dropped", "partitioned", "duplicated", "out_of_range")


def _links(d: dict, where: str) -> dict[str, dict]:
    for name, st in d.items():
        if not isinstance(name, str) or "->" not in name or not isinstance(st, dict):
            raise ReportError(f"{where}: bad link {name!r}")
        if not all(isinstance(st.get(k, 0), int) for k in _LINK_COUNTS):
            raise ReportError(f"{where}: link {name}: counts must be integers")
    return d


def _delays(d: dict, where: str) -> dict[str, list[float]]:
    out = {}
    for name, values in d.items():
        if not isinstance(values, list) or not all(isinstance(v, int | float) for v in values):
            raise ReportError(f"{where}: delays of {name!r} must be numbers")
        out[name] = [float(v) for v in values]
    return out


def rejected(receive: dict[str, dict]) -> int:
    """The messages refused by the subscriptions of one process (its report's ``receive``)."""
    return sum(int(s.get("rejected", 0)) for s in receive.values())


def tick_errors(outputs: Mapping[str, Sequence[str]]) -> dict[str, str]:
    """Per process whose output logged a failed tick: the exception's line after it (an agent
    that raises stops, and the plant's firmware holds its robot: the run must say why)."""
    out = {}
    for role, lines in outputs.items():
        failed = [i for i, line in enumerate(lines) if " failed" in line]
        if failed:
            after = lines[failed[0] + 1 :]
            cause = [ln for ln in after if ln.strip() and not ln.startswith((" ", "Traceback"))]
            out[role] = (cause or [lines[failed[0]]])[0].strip()
    return out
