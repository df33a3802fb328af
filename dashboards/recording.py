"""Is a recording complete? One definition, for every mode (in process, processes, by hand).

A recording is *complete* when, for every stream every source says it sent
(``{source: {stream: {"batches", "rows"}}}``, what
``formation.telemetry.Telemetrist.sent`` counts), the recorder logged
exactly as many batches and rows (duplicates not counted twice), nothing
arrived that no source sent (a forged or mislabelled stream), no batch
failed to log, and the file was finalised (it has its footer). A source with a
life that was killed before it could say what it sent (a scheduled crash:
SIGKILL) is *unchecked*: its streams need at least what its other lives sent.
:meth:`RecordingStatus.from_counts` decides it; :class:`RecorderReport` is
what a recorder says when it stops (the recorder process prints it as one
JSON line); :func:`recording_summary` turns either that report, or for a
recorder that died, what its file holds (:func:`dashboards.rrd.inspect_recording`,
repaired with ``rerun rrd merge``), into the summary's ``recording`` section.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dashboards.rrd import Counts, RecordingInspection, inspect_recording, repair_recording


class ReportFormatError(ValueError):
    """A recorder report or recording status that does not have the documented shape."""


def _count(d: Any, where: str) -> tuple[int, int]:
    if not isinstance(d, dict):
        raise ReportFormatError(f"{where}: expected {{batches, rows}}, got {d!r}")
    b, r = d.get("batches", 0), d.get("rows", 0)
    if not (isinstance(b, int) and isinstance(r, int)) or b < 0 or r < 0:
        raise ReportFormatError(f"{where}: batches and rows must be ints >= 0, got {d!r}")
    return b, r


def check_counts(counts: Any, where: str = "counts") -> Counts:
    """``counts`` if it is ``{source: {stream: {"batches": int, "rows": int}}}``, else raise."""
    if not isinstance(counts, dict):
        raise ReportFormatError(f"{where}: expected an object, got {type(counts).__name__}")
    out: Counts = {}
    for source, per in counts.items():
        if not isinstance(per, dict):
            raise ReportFormatError(f"{where}[{source!r}]: expected an object of streams")
        out[str(source)] = {}
        for stream, c in per.items():
            b, r = _count(c, f"{where}[{source!r}][{stream!r}]")
            out[str(source)][str(stream)] = {"batches": b, "rows": r}
    return out


@dataclass(frozen=True)
class StreamStatus:
    """One stream (``source:stream``): what was sent against what was logged."""

    sent_batches: int
    sent_rows: int
    received_batches: int
    received_rows: int

    @property
    def complete(self) -> bool:
        return (self.sent_batches, self.sent_rows) == (self.received_batches, self.received_rows)


@dataclass(frozen=True)
class RecordingStatus:
    """The one answer to "is this recording complete?" (see the module docstring)."""

    complete: bool
    rows_sent: int
    rows_received: int
    batches_sent: int
    batches_received: int
    streams: dict[str, StreamStatus] = field(default_factory=dict)
    missing: tuple[str, ...] = ()  # sent streams not logged whole
    unexpected: tuple[str, ...] = ()  # logged streams no source sent
    unchecked: tuple[str, ...] = ()  # sources with a life that never said what it sent
    errors: int = 0  # batches received that could not be logged
    finalised: bool = True  # the file has its footer

    @classmethod
    def from_counts(
        cls, sent: Counts, received: Counts, *, errors: int = 0, finalised: bool = True,
        unchecked: Iterable[str] = (),
    ) -> RecordingStatus:  # fmt: skip
        """Compare what the sources ``sent`` with what the recorder ``received`` (logged);
        for an ``unchecked`` source, received must be at least what was sent."""
        unchecked = tuple(sorted(set(unchecked)))
        sent, received = check_counts(sent, "sent"), check_counts(received, "received")
        streams: dict[str, StreamStatus] = {}
        loose: set[str] = set()  # the streams of unchecked sources
        for source in sorted(set(sent) | set(received)):
            names = set(sent.get(source, {})) | set(received.get(source, {}))
            for stream in sorted(names):
                s = sent.get(source, {}).get(stream, {"batches": 0, "rows": 0})
                r = received.get(source, {}).get(stream, {"batches": 0, "rows": 0})
                if s["batches"] == 0 and r["batches"] == 0:
                    continue  # declared, never used: nothing to record
                key = f"{source}:{stream}"
                streams[key] = StreamStatus(s["batches"], s["rows"], r["batches"], r["rows"])
                if source in unchecked:
                    loose.add(key)

        def short(key: str, v: StreamStatus) -> bool:
            if key in loose:
                return v.received_batches < v.sent_batches or v.received_rows < v.sent_rows
            return v.sent_batches > 0 and not v.complete

        missing = tuple(k for k, v in streams.items() if short(k, v))
        unexpected = tuple(k for k, v in streams.items() if not v.sent_batches and k not in loose)
        return cls(
            complete=not missing and not unexpected and errors == 0 and finalised,
            rows_sent=sum(v.sent_rows for v in streams.values()),
            rows_received=sum(v.received_rows for v in streams.values()),
            batches_sent=sum(v.sent_batches for v in streams.values()),
            batches_received=sum(v.received_batches for v in streams.values()),
            streams=streams,
            missing=missing,
            unexpected=unexpected,
            unchecked=unchecked,
            errors=int(errors),
            finalised=bool(finalised),
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["missing"], d["unexpected"] = list(self.missing), list(self.unexpected)
        d["unchecked"] = list(self.unchecked)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> RecordingStatus:
        if not isinstance(d, dict):
            raise ReportFormatError(f"recording status: expected an object, got {d!r}")
        try:
            streams = {k: StreamStatus(**v) for k, v in d.get("streams", {}).items()}
            return cls(
                complete=bool(d["complete"]),
                rows_sent=int(d["rows_sent"]),
                rows_received=int(d["rows_received"]),
                batches_sent=int(d["batches_sent"]),
                batches_received=int(d["batches_received"]),
                streams=streams,
                missing=tuple(d.get("missing", ())),
                unexpected=tuple(d.get("unexpected", ())),
                unchecked=tuple(d.get("unchecked", ())),
                errors=int(d.get("errors", 0)),
                finalised=bool(d.get("finalised", True)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ReportFormatError(f"recording status: {exc}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> RecordingStatus:
        try:
            return cls.from_dict(json.loads(text))
        except ValueError as exc:
            raise ReportFormatError(f"recording status: not JSON: {exc}") from None


@dataclass(frozen=True)
class RecorderReport:
    """What a recorder says when it stops (the recorder process's last stdout line)."""

    run_id: str
    path: str
    stopped_by: str
    counts: Counts  # distinct batches and rows received per source and stream (as sent)
    errors: int = 0  # batches that could not be logged
    duplicates: int = 0  # batches received twice (logged once)
    late: int = 0  # batches that came after the file was closed
    malformed: int = 0  # payloads on the telemetry keys that were not telemetry
    control_ignored: int = 0  # Control messages that may not stop this recorder
    missing_seq: dict[str, list[int]] = field(default_factory=dict)  # per stream, seq gaps
    file_bytes: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0  # the recorder process's CPU (all its threads) when it reported

    @classmethod
    def of(cls, recorder: Any, run_id: str, path: str | Path, stopped_by: str,
           **more: Any) -> RecorderReport:  # fmt: skip
        """The report of a closed ``recorder`` (:class:`dashboards.recorder.Recorder`) that
        wrote ``path``; ``more``: what only its process knows (malformed payloads, ...)."""
        st = recorder.stats()
        p = Path(path)
        more.setdefault("cpu_s", round(time.process_time(), 3))
        return cls(
            run_id=run_id,
            path=str(p),
            stopped_by=stopped_by,
            counts=recorder.counts(),
            errors=st["errors"],
            duplicates=st["duplicates"],
            late=st["late"],
            missing_seq={k: v["missing_seq"] for k, v in st["streams"].items() if v["missing"]},
            file_bytes=p.stat().st_size if p.exists() else 0,
            **more,
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["recorder"] = d.pop("run_id")  # the line starts {"recorder": <run>, ...}
        d = {"recorder": d.pop("recorder"), **d}
        d["rows"] = sum(c["rows"] for per in self.counts.values() for c in per.values())
        d["batches"] = sum(c["batches"] for per in self.counts.values() for c in per.values())
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: Any) -> RecorderReport:
        if not isinstance(d, dict) or "recorder" not in d:
            raise ReportFormatError("recorder report: expected an object with 'recorder'")
        try:
            return cls(
                run_id=str(d["recorder"]),
                path=str(d["path"]),
                stopped_by=str(d.get("stopped_by")),
                counts=check_counts(d.get("counts", {}), "recorder report counts"),
                errors=int(d.get("errors", 0)),
                duplicates=int(d.get("duplicates", 0)),
                late=int(d.get("late", 0)),
                malformed=int(d.get("malformed", 0)),
                control_ignored=int(d.get("control_ignored", 0)),
                missing_seq={
                    str(k): [int(x) for x in v] for k, v in d.get("missing_seq", {}).items()
                },
                file_bytes=int(d.get("file_bytes", 0)),
                wall_s=float(d.get("wall_s", 0.0)),
                cpu_s=float(d.get("cpu_s", 0.0)),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ReportFormatError(f"recorder report: {exc}") from None

    @classmethod
    def from_json(cls, text: str) -> RecorderReport:
        try:
            return cls.from_dict(json.loads(text))
        except ValueError as exc:
            if isinstance(exc, ReportFormatError):
                raise
            raise ReportFormatError(f"recorder report: not JSON: {exc}") from None

    @classmethod
    def from_output(cls, lines: list[str]) -> RecorderReport | None:
        """The last report line among a recorder process's output lines, if any parses."""
        for line in reversed(lines):
            if line.startswith('{"recorder"'):
                try:
                    return cls.from_json(line)
                except ReportFormatError:
                    return None
        return None


def recording_summary(
    path: str | Path,
    sent: Counts,
    report: RecorderReport | None,
    *,
    exit_code: int | None = None,
    repair: bool = True,
    unchecked: Iterable[str] = (),
) -> dict[str, Any]:
    """The summary's ``recording`` section, from the recorder's report or, without one, its file.

    Without a report the recorder died before it could finalise (SIGKILL, a
    crash): the file is inspected (rows it holds as of the recorder's last
    checkpoint), repaired into ``<name>.repaired.rrd`` when it lacks its
    footer (``repair``), and the section says so in ``note``.
    """
    p = Path(path)
    out: dict[str, Any] = {"path": str(p), "exit_code": exit_code}
    if report is not None:
        status = RecordingStatus.from_counts(sent, report.counts, errors=report.errors,
                                             unchecked=unchecked)  # fmt: skip
        out.update(status.to_dict())
        out.update(file_bytes=p.stat().st_size if p.exists() else 0, recorder=report.to_dict())
        out["recorder"].pop("counts", None)  # in "streams" already
        return out
    insp: RecordingInspection = inspect_recording(p)
    repaired = None
    if repair and insp.readable and not insp.has_footer and insp.chunks:
        try:
            repaired = str(repair_recording(p))
        except Exception as exc:  # noqa: BLE001 - the summary says so instead
            out["repair_error"] = f"{type(exc).__name__}: {exc}"
    status = RecordingStatus.from_counts(sent, insp.received, finalised=insp.has_footer,
                                         unchecked=unchecked)  # fmt: skip
    out.update(status.to_dict())
    code = f" (exit code {exit_code})" if exit_code is not None else ""
    note = f"recorder died{code}; the file holds {insp.rows} telemetry rows"
    note += f" ({insp.entity_rows} Rerun rows in {insp.chunks} chunks)"
    if repaired:
        note += f"; repaired to {repaired}"
    elif not p.exists():
        note = f"recorder died{code} before it wrote {p}"
    elif not insp.readable:
        note = f"recorder died{code}; the file is unreadable: {insp.error}"
    out.update(file_bytes=insp.file_bytes, note=note, repaired=repaired, inspection=insp.to_dict())
    return out
