"""A recording file on disk: verify it, repair it, and say what a partial one holds.

``rerun rrd verify`` and ``rerun rrd merge`` are Rerun's own CLI; a file a
killed writer left has no footer (manifest), which ``rerun rrd verify``
rejects while ``rerun.chunk.RrdReader(path).stream()`` still reads every
chunk written. :func:`inspect_recording` counts those chunks and rows and
reads the recorder's last ``recording/received`` checkpoint (see
:mod:`dashboards.recorder`), so a summary can say what a cut file holds.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from dashboards.paths import Paths
from dashboards.viewer import rerun_executable

Counts = dict[str, dict[str, dict[str, int]]]  # {source: {stream: {"batches": b, "rows": r}}}


class RecordingPathError(ValueError):
    """A recording path that cannot be written; the message names it and says why."""


def check_writable(path: str | Path) -> Path:
    """``path`` if a recording can be written there (its folder is created), else raise."""
    p = Path(path)
    if p.is_dir():
        raise RecordingPathError(f"{p}: is a folder, not a .rrd file")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingPathError(f"{p}: cannot create its folder: {exc.strerror}") from None
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise RecordingPathError(f"{p}: not writable")
    return p


def verify_recording(path: str | Path) -> tuple[bool, str]:
    """``rerun rrd verify PATH``: (passed, its output)."""
    exe = rerun_executable()
    if exe is None:
        return False, "the rerun CLI is not installed"
    p = subprocess.run(
        [exe, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    return p.returncode == 0, (p.stdout + p.stderr).strip()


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


@dataclass(frozen=True)
class RecordingInspection:
    """What a recording file holds, read chunk by chunk (a file without footer too).

    ``received`` and ``rows`` are the recorder's last checkpoint of the
    telemetry it had logged (rewritten every ``CHECKPOINT_S`` and at close),
    so for a killed recorder they may lag what the file holds by that long;
    ``entity_rows`` counts every temporal row of every entity in the file.
    """

    path: str
    file_bytes: int
    has_footer: bool
    readable: bool
    chunks: int = 0
    entity_rows: int = 0
    received: Counts = field(default_factory=dict)
    error: str = ""

    @property
    def rows(self) -> int:
        """Telemetry rows the file holds, as of the recorder's last checkpoint."""
        return sum(c["rows"] for per in self.received.values() for c in per.values())

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "file_bytes": self.file_bytes,
            "has_footer": self.has_footer,
            "readable": self.readable,
            "chunks": self.chunks,
            "entity_rows": self.entity_rows,
            "rows": self.rows,
            "received": self.received,
            "error": self.error,
        }


def inspect_recording(path: str | Path) -> RecordingInspection:
    """Chunks, rows and the last received-checkpoint of the .rrd at ``path``; never raises."""
    import rerun.chunk as rrc  # heavy (rerun + pyarrow): only when a file is read

    p = Path(path)
    if not p.is_file():
        return RecordingInspection(str(p), 0, False, False, error="no such file")
    size = p.stat().st_size
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "RRD file has no footer": that is what we ask
            reader = rrc.RrdReader(p)
            try:
                reader.store()
                footer = True
            except (RuntimeError, ValueError):
                footer = False
            chunks = rows = 0
            received_text = None
            for chunk in reader.stream():
                chunks += 1
                if not chunk.is_static:
                    rows += chunk.num_rows
                elif chunk.entity_path.strip("/") == Paths.RECEIVED:
                    col = chunk.to_record_batch().column("TextDocument:text")
                    if len(col):
                        received_text = col[len(col) - 1].as_py()
    except Exception as exc:  # noqa: BLE001 - a damaged file is reported, not raised
        return RecordingInspection(str(p), size, False, False, error=f"{type(exc).__name__}: {exc}")
    received: Counts = {}
    if received_text:
        text = received_text[0] if isinstance(received_text, list) else received_text
        try:
            received = json.loads(text)
        except (TypeError, ValueError):
            received = {}
    return RecordingInspection(str(p), size, footer, True, chunks, rows, received)


class _DeclinedImport:
    """A meta path finder that refuses some top-level packages (see :func:`decline_pandas`)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        self.names = names

    def find_spec(self, name: str, path: object = None, target: object = None) -> None:
        if name.partition(".")[0] in self.names:
            raise ImportError(f"{name} is not imported by a recorder process")


def decline_pandas() -> None:
    """In a recorder process of its own, before Rerun is imported: pyarrow imports pandas,
    when it is installed, to ask whether the arrays Rerun hands it are DataFrames (0.25 s of
    the recorder's 0.85 s start-up here, and its memory). The recorder never logs one, and
    pyarrow without pandas is one of its supported set-ups. Not for a process that might run
    a sweep: only the recorders' entry points call it."""
    if "pandas" not in sys.modules and not any(
        isinstance(f, _DeclinedImport) for f in sys.meta_path
    ):
        sys.meta_path.insert(0, _DeclinedImport(("pandas",)))
