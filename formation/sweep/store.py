"""A sweep's folder: one row file per finished run, compacted into the tables.

Layout of ``DIR``::

    experiment.json      what was run (fingerprint, axes, seeds, sessions)
    rows/<run_id>.json   one finished run each, written to a temp name, fsynced and renamed
    results.parquet      the tidy table (one row per run), rebuilt from rows/
    results.csv          the same, as CSV
    aggregate.csv, figures/, report.md   (report.py)

A row file exists only once its run has finished (rename is atomic), so a sweep that is
stopped at any moment loses no finished run and never leaves half a row; a second sweep on
the same folder skips every run that has a row file.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from formation.run_outputs import RUN_FILES
from formation.sweep.experiment import Experiment, ExperimentError

TABLE_META_KEY = b"formation.sweep"  # parquet key-value metadata: the experiment, as JSON
# The table's first columns, in order; then the parameters, then the metrics.
ID_COLUMNS = ("run_id", "point", "replicate", "seed", "controller", "status", "error")
TAIL_COLUMNS = (
    "wall_time_s", "run_time_s", "final_state_digest", "worker", "session", "code",
    "finished_at", "overrides",
)  # fmt: skip


class Store:
    """The results folder of one experiment."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.rows_dir = self.folder / "rows"

    # -- the experiment's identity ------------------------------------------------------
    def open(self, ex: Experiment, meta: dict[str, Any]) -> int:
        """Create or reopen the folder for ``ex``; returns this session's number (1, 2, ...).

        A folder holding another experiment (other scenario, axes, [set], duration, mode or
        seeding) is refused: its rows would not be comparable. More or fewer seeds is fine.
        So is a ``formation run`` folder (its files and the sweep's would mix).
        """
        if self.folder.exists() and not self.folder.is_dir():
            raise ExperimentError(f"{self.folder}: is a file, not a folder; use another --out")
        for name in RUN_FILES:  # what formation run always writes
            if (self.folder / name).exists():
                raise ExperimentError(f"{self.folder}: holds a run ({name}), not a sweep's "
                                      "results; use another --out")  # fmt: skip
        self.rows_dir.mkdir(parents=True, exist_ok=True)
        for tmp in self.rows_dir.glob(".*.tmp"):  # a write cut short by a kill
            tmp.unlink(missing_ok=True)
        path = self.folder / "experiment.json"
        parts = ex.fingerprint_parts()
        session = 1
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise ExperimentError(f"{path}: unreadable ({exc}); use another --out") from None
            if old.get("fingerprint") != ex.fingerprint():
                changed = [k if k != "[set]" else "[set] or --duration"
                           for k in parts if old.get("parts", {}).get(k) != parts[k]]  # fmt: skip
                raise ExperimentError(
                    f"{self.folder}: holds the results of another experiment "
                    f"(differs in: {', '.join(changed) or 'fingerprint'}); use another --out"
                )
            session = int(old.get("sessions", 0)) + 1
        doc = {"fingerprint": ex.fingerprint(), "parts": parts, "sessions": session, **meta}
        write_atomic(path, json.dumps(doc, indent=2, default=str) + "\n")
        return session

    def meta(self) -> dict[str, Any]:
        path = self.folder / "experiment.json"
        if not path.exists():
            raise ExperimentError(f"{self.folder}: not a sweep folder (no experiment.json)")
        return json.loads(path.read_text())

    # -- rows ---------------------------------------------------------------------------
    def done_ids(self, failed_too: bool = True) -> set[str]:
        """Runs with a row file: finished, ok or failed (only ok ones if not ``failed_too``)."""
        if not self.rows_dir.exists():
            return set()
        paths = self.rows_dir.glob("*.json")
        if failed_too:
            return {p.stem for p in paths}
        return {p.stem for p in paths if json.loads(p.read_text()).get("status") == "ok"}

    def write_row(self, row: dict[str, Any]) -> Path:
        """Write one run's row atomically (temp file, fsync, rename)."""
        path = self.rows_dir / f"{row['run_id']}.json"
        write_atomic(path, json.dumps(_jsonable(row), allow_nan=True) + "\n")
        return path

    def rows(self, ids: set[str] | None = None) -> list[dict[str, Any]]:
        out = []
        for p in sorted(self.rows_dir.glob("*.json")):
            if ids is None or p.stem in ids:
                out.append(json.loads(p.read_text()))
        return out

    # -- tables -------------------------------------------------------------------------
    def compact(self, ids: set[str] | None, meta: dict[str, Any]):
        """Rebuild results.parquet and results.csv from the row files; returns the table.

        ``ids`` limits the table to the runs of the current plan (a folder may hold rows
        of more seeds than asked for this time); ``meta`` goes into the parquet metadata
        so the table alone is enough to rebuild the report.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        frame = table_frame(self.rows(ids), meta.get("axes_names", []))
        table = pa.Table.from_pandas(frame, preserve_index=False)
        schema_meta = dict(table.schema.metadata or {})
        schema_meta[TABLE_META_KEY] = json.dumps(meta, default=str).encode()
        table = table.replace_schema_metadata(schema_meta)
        tmp = self.folder / ".results.parquet.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.folder / "results.parquet")
        write_atomic(self.folder / "results.csv", frame.to_csv(index=False))
        return frame


def table_frame(rows: list[dict[str, Any]], axes_names: list[str]):
    """The tidy table: id columns, parameters, metrics (sorted), then the run's bookkeeping."""
    import pandas as pd

    frame = pd.DataFrame(rows)
    for col in ID_COLUMNS + TAIL_COLUMNS:
        if col not in frame:
            frame[col] = pd.Series(dtype=object)
    frame = frame.drop(columns=[c for c in ("traceback",) if c in frame])
    params = [c for c in axes_names if c in frame]
    fixed = set(ID_COLUMNS) | set(TAIL_COLUMNS) | set(params)
    metrics = sorted(c for c in frame.columns if c not in fixed)
    frame = frame[list(ID_COLUMNS) + params + metrics + list(TAIL_COLUMNS)]
    if len(frame):
        frame = frame.sort_values(["point", "replicate"], kind="stable").reset_index(drop=True)
    return frame


def read_table(folder: str | Path):
    """``(frame, meta)`` from ``folder/results.parquet`` alone."""
    import pyarrow.parquet as pq

    path = Path(folder) / "results.parquet"
    if not path.exists():
        raise ExperimentError(f"{path}: no such table (run the sweep first)")
    table = pq.read_table(path)
    raw = (table.schema.metadata or {}).get(TABLE_META_KEY)
    if raw is None:
        raise ExperimentError(
            f"{path}: not a formation sweep table (no {TABLE_META_KEY.decode()} metadata)"
        )
    return table.to_pandas(), json.loads(raw)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the whole new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    """NaN stays NaN (json allows it with allow_nan); numpy scalars become Python numbers."""
    out = {}
    for k, v in row.items():
        if hasattr(v, "item") and not isinstance(v, (list, dict, str)):
            v = v.item()
        if isinstance(v, float) and math.isinf(v):
            v = None
        out[k] = v
    return out
