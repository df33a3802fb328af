"""Reading recordings back, and the report figures of one or more runs.

:func:`read_recording` loads a .rrd with Rerun's own reader
(``rerun.chunk.RrdReader(path).stream()``: every row of every chunk, so two
rows of one entity at the same tick both stay, unlike a latest-at table)
into per-entity tables. :func:`make_report` draws, for runs given as
recordings or run folders (``summary.json`` + ``history.npz`` +
``recording.rrd``):

* ``fig2_fig3.png``: the paper's Fig. 2/3 pair, one column per run (L1 then
  PID): trajectories with obstacles, detection rings and formation
  snapshots; the formation error with the switches marked;
* ``formation_error_compare.png`` (two runs or more): the team errors overlaid;
* ``faults_<label>.png`` for a run with injected faults: the formation error
  against them, and per channel, link and process what was injected
  (:mod:`dashboards.fault_panel`) next to what the receivers measured;
* ``figures.md``: the runs in a table and notes (said on the figures too): a
  run empty or partial, runs compared that differ in duration, team or scenario.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from dashboards.fault_panel import FaultRow, Series, draw_faults, fault_rows
from dashboards.figures import (
    MAP_WIDTH_IN,
    colour,
    footnote,
    has_error,
    map_aspect,
    plot_error,
    plot_trajectories,
    plt,
    trajectory_bounds,
)
from dashboards.paths import TICK, TIME, Paths
from dashboards.report_checks import ReportError, map_extras, paired_summary, summary_scenario
from dashboards.report_notes import _secs, notes_of, run_notes
from dashboards.report_notes import compare_notes as compare_notes  # where it was
from dashboards.runinfo import RunInfo
from formation.history import team_error

CONTROLLER_ORDER = {"l1": 0, "pid": 1, "lqr": 2}


# -- reading a recording -------------------------------------------------------------------
@dataclass
class Entity:
    """One entity of a recording: its static components and its temporal rows."""

    path: str
    static: dict[str, Any] = field(default_factory=dict)  # component -> python value
    table: pa.Table | None = None  # tick, sim_time (s), components; sorted by tick

    def __len__(self) -> int:
        return 0 if self.table is None else self.table.num_rows

    @property
    def ticks(self) -> np.ndarray:
        return np.zeros(0, np.int64) if self.table is None else self.table[TICK].to_numpy()

    @property
    def times(self) -> np.ndarray:
        return np.zeros(0) if self.table is None else self.table[TIME].to_numpy()

    def components(self) -> list[str]:
        names = [] if self.table is None else self.table.column_names
        return [c for c in names if c not in (TICK, TIME)]

    def column(self, component: str) -> list:
        """The component's value in each row (a list per row), [] if absent."""
        if self.table is None or component not in self.table.column_names:
            return []
        return self.table[component].to_pylist()

    def scalars(self, component: str = "Scalars:scalars") -> np.ndarray:
        """(rows, series) of a Scalars entity."""
        rows = self.column(component)
        if not rows:
            return np.zeros((0, 0))
        width = max(len(r or ()) for r in rows)
        out = np.full((len(rows), width), np.nan)
        for k, r in enumerate(rows):
            if r:
                out[k, : len(r)] = [np.nan if v is None else v for v in r]
        return out

    def vec2(self, component: str = "Points2D:positions") -> np.ndarray:
        """(rows, 2): the first 2D vector of each row (NaN where empty)."""
        rows = self.column(component)
        out = np.full((len(rows), 2), np.nan)
        for k, r in enumerate(rows):
            if r:
                out[k] = r[0]
        return out

    def texts(self, component: str = "TextLog:text") -> list[str]:
        return [r[0] if r else "" for r in self.column(component)]


@dataclass
class Recording:
    """A .rrd read back: entities by path (without the leading slash)."""

    path: Path
    entities: dict[str, Entity]
    blueprints: int = 0
    chunks: int = 0

    def __contains__(self, path: str) -> bool:
        return path.strip("/") in self.entities

    def entity(self, path: str) -> Entity:
        """The entity at ``path`` (an empty one if the recording has none)."""
        return self.entities.get(path.strip("/"), Entity(path.strip("/")))

    def under(self, prefix: str) -> list[str]:
        p = prefix.strip("/") + "/"
        return sorted(e for e in self.entities if e.startswith(p))

    def info(self) -> dict[str, Any]:
        """The JSON facts logged at ``scenario/info`` ({} if absent)."""
        text = self.entity(Paths.SCENARIO_INFO).static.get("TextDocument:text")
        if not text:
            return {}
        try:
            return json.loads(text[0] if isinstance(text, list) else text)
        except (ValueError, TypeError):
            return {}

    def robots(self) -> list[int]:
        ids = {int(p.split("/")[2]) for p in self.under(Paths.ROBOTS) if p.count("/") == 2}
        return sorted(ids)


def _plain(rb: pa.RecordBatch) -> dict[str, pa.Array]:
    """Columns without rerun's metadata, sim_time as float seconds, RowId dropped."""
    cols: dict[str, pa.Array] = {}
    for name, col in zip(rb.schema.names, rb.columns):
        if name.startswith("rerun.controls"):
            continue
        if name == TIME:
            col = pa.array(col.cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9)
        cols[name] = col
    return cols


def read_recording(path: str | Path) -> Recording:
    """Every entity of the recording's first recording store, as tables.

    Works on a file without footer too (a killed writer): the chunks are
    streamed, not looked up through the footer's manifest.
    """
    import rerun.chunk as rrc

    p = Path(path)
    if not p.exists():
        raise ReportError(f"{p}: no such recording")
    temporal: dict[str, list[pa.Table]] = {}
    static: dict[str, dict[str, Any]] = {}
    chunks = 0
    try:  # a file cut in the middle of a frame, or not a recording, fails here in one line
        with warnings.catch_warnings():  # no footer (a killed writer): streamed all the same
            warnings.filterwarnings("ignore", message="RRD file has no footer")
            reader = rrc.RrdReader(p)
        for chunk in reader.stream():
            chunks += 1
            ent = chunk.entity_path.strip("/")
            cols = _plain(chunk.to_record_batch())
            if chunk.is_static:
                st = static.setdefault(ent, {})
                for name, col in cols.items():
                    if len(col):
                        st[name] = col[len(col) - 1].as_py()
            elif TICK in cols:
                temporal.setdefault(ent, []).append(pa.table(cols))
    except (RuntimeError, ValueError, OSError) as exc:
        raise ReportError(f"{p}: not a readable recording: {exc}") from None
    entities: dict[str, Entity] = {}
    for ent in sorted(set(temporal) | set(static)):
        table = None
        if ent in temporal:
            table = pa.concat_tables(temporal[ent], promote_options="default")
            table = table.take(pa.compute.sort_indices(table[TICK]))  # stable: file order kept
        entities[ent] = Entity(ent, static.get(ent, {}), table)
    return Recording(p, entities, len(reader.blueprints()), chunks)


# -- runs ------------------------------------------------------------------------------------
@dataclass
class Run:
    """What the figures need of one run, from a folder, a recording, or both."""

    source: Path
    label: str
    controller: str
    history: dict[str, np.ndarray]
    switches: list[dict]
    obstacles: np.ndarray
    detection_radius: float
    robot_radius: float
    summary: dict | None = None
    recording: Recording | None = None
    faults: dict = field(default_factory=dict)
    reference: str | None = None  # the formation held when nothing is in the way
    scenario: str = ""
    n_robots: int = 0
    duration_s: float = 0.0  # simulated: the summary's sim_time_s, else what the data span
    planned_s: float | None = None  # the recording's scenario duration (a recording alone)
    complete: bool = True  # the summary's word (a run stopped early is not)
    period_s: float = 0.05  # between two samples of the history (the formation period)
    walls: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # x1, y1, x2, y2, th
    tracks: dict[int, np.ndarray] = field(default_factory=dict)  # moving obstacles, at "t"

    def data_end(self) -> dict[str, float | None]:
        """The last time any robot has a position, and a formation error (None: never)."""
        t, out = self.history["t"], {}
        for what, key in (("positions", "positions"), ("formation error", "errors")):
            a = np.asarray(self.history[key], dtype=float)
            seen = np.flatnonzero(np.isfinite(a.reshape(len(t), -1)).any(axis=1) if a.size else [])
            out[what] = float(t[seen[-1]]) if len(seen) else None
        return out


def _at(ent: Entity, ticks: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (rows of ``ent``) at ``ticks``; NaN where the entity has no row."""
    out = np.full((len(ticks), *values.shape[1:]), np.nan)
    have = ent.ticks
    if not len(have):
        return out
    k = np.clip(np.searchsorted(have, ticks), 0, len(have) - 1)
    hit = have[k] == ticks
    out[hit] = values[k[hit]]
    return out


def history_from_recording(rec: Recording) -> dict[str, np.ndarray]:
    """The :class:`formation.history.RunHistory` arrays, rebuilt at the protocol ticks."""
    robots = rec.robots()
    n = len(robots)
    target = rec.entity(Paths.TARGET)
    base = target if len(target) else rec.entity(Paths.robot_error(robots[0] if robots else 0))
    ticks, keep = np.unique(base.ticks, return_index=True)
    t = base.times[keep]
    fall_tick: dict[int, int] = {}  # robot -> the tick it fell
    falls = rec.entity(Paths.event("fall"))
    for tick, text in zip(falls.ticks, falls.texts()):
        m = re.search(r"robot (\d+)", text)
        if m:
            fall_tick.setdefault(int(m.group(1)), int(tick))
    pos = np.full((len(ticks), n, 2), np.nan)
    slots = np.full((len(ticks), n, 2), np.nan)
    heads = np.full((len(ticks), n), np.nan)
    errs = np.full((len(ticks), n), np.nan)
    forms = np.full((len(ticks), n), -1)
    tilt = np.full((len(ticks), n), np.nan)
    for k, i in enumerate(robots):
        ent = rec.entity(Paths.robot(i))
        pos[:, k] = _at(ent, ticks, ent.vec2())
        ent = rec.entity(Paths.slot(i))
        slots[:, k] = _at(ent, ticks, ent.vec2())
        ent = rec.entity(Paths.heading(i))
        v = ent.vec2("Arrows2D:vectors")
        heads[:, k] = _at(ent, ticks, np.arctan2(v[:, 1], v[:, 0]))
        ent = rec.entity(Paths.robot_error(i))
        e = _at(ent, ticks, ent.scalars()[:, 0] if len(ent) else np.zeros(0))
        if i in fall_tick:
            e[ticks >= fall_tick[i]] = np.nan
        errs[:, k] = e
        ent = rec.entity(Paths.robot_plot(i, "formation"))
        f = _at(ent, ticks, ent.scalars()[:, 0] if len(ent) else np.zeros(0))
        forms[:, k] = np.where(np.isfinite(f), f, -1).astype(int)
        ent = rec.entity(Paths.robot_plot(i, "tilt"))
        tilt[:, k] = _at(ent, ticks, ent.scalars()[:, 0] if len(ent) else np.zeros(0))
    tg = target.vec2()[keep] if len(target) else np.full((len(ticks), 2), np.nan)
    return {
        "t": t,
        "positions": pos,
        "headings": heads,
        "slots": slots,
        "errors": errs,
        "formations": forms,
        "target": tg,
        "tilt": tilt,
    }


def switches_from_recording(rec: Recording, info: dict) -> list[dict]:
    """The team's formation changes (first robot to switch leads), from events/switch."""
    names = info.get("formations") or []
    ref = info.get("reference_formation", 0)
    current = names[ref] if ref < len(names) else None
    ent = rec.entity(Paths.event("switch"))
    out = []
    for t, text in sorted(zip(ent.times, ent.texts())):
        m = re.search(r"(\S+) -> (\S+)\s*$", text)
        if not m:
            continue
        frm, to = m.groups()
        if current is None:
            current = frm
        if to != current:
            out.append({"t": round(float(t), 9), "from": current, "to": to})
            current = to
    return out


def _load_history(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def load_run(path: str | Path) -> Run:
    """A run from a run folder or a .rrd (a folder's recording.rrd is used if present, and
    only with a summary.json of the same run: :func:`dashboards.report_checks.paired_summary`)."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    rrd = p if p.suffix == ".rrd" else folder / "recording.rrd"
    summary_path = folder / "summary.json"
    hist_path = folder / "history.npz"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    rec = read_recording(rrd) if rrd.exists() else None
    rec_id = None if rec is None else str(rec.info().get("run_id") or "")
    summary = paired_summary(summary, summary_path, rec_id, rrd, rrd_given=p.suffix == ".rrd")
    if summary is None and rec is None:
        raise ReportError(f"{p}: neither a recording nor a run folder (summary.json)")
    if p.suffix != ".rrd" and hist_path.exists():
        history = _load_history(hist_path)
    elif rec is not None:
        history = history_from_recording(rec)
    else:
        raise ReportError(f"{folder}: no history.npz and no recording.rrd")
    recorded = rec.info() if rec is not None else {}
    if recorded:
        info = RunInfo.from_dict(recorded)
    else:
        sc = summary_scenario(summary)
        info = RunInfo.from_scenario(sc) if sc is not None else RunInfo()
    faults = dict(info.faults)
    if summary is not None and isinstance(summary.get("faults"), dict):
        faults = {**faults, **summary["faults"]}
    obstacles = np.asarray(info.obstacles, dtype=float).reshape(-1, 3)
    controller = (summary or {}).get("controller") or info.controller or "?"
    seed = (summary or {}).get("seed", info.seed)
    if summary is None and rec is not None:  # a recording alone (neither at all is refused above)
        switches = switches_from_recording(rec, recorded)
    else:
        switches = (summary or {}).get("formation_switches", [])
    label = f"{controller.upper()} (seed {seed})"
    t = history["t"]
    step = info.formation_period_s or (summary or {}).get("formation_period_s") or 0.0
    span = float(t[-1]) + step if len(t) else 0.0  # the last sample is one period before the end
    s = summary or {}
    walls, tracks = map_extras(info, t)
    return Run(
        p, label, controller, history, switches, obstacles, info.detection_radius,
        info.robot_radius(0), summary, rec, faults, info.reference_name,
        scenario=s.get("scenario") or info.scenario,
        n_robots=int(s.get("agents") or info.n_robots or np.asarray(history["positions"]).shape[1]),
        duration_s=float(s["sim_time_s"]) if s.get("sim_time_s") is not None else span,
        planned_s=info.duration_s if summary is None and info.duration_s else None,
        complete=bool(s.get("complete", True)), period_s=float(step or 0.05),
        walls=walls, tracks=tracks,
    )  # fmt: skip


def find_runs(paths: list[str | Path]) -> list[Run]:
    """Runs at ``paths``: recordings, run folders, or folders of those; L1 first, then PID."""
    runs: list[Run] = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise ReportError(f"{p}: no such file or folder")
        if p.is_dir() and not any((p / f).exists() for f in ("summary.json", "recording.rrd")):
            found = sorted(
                [d for d in p.iterdir() if d.is_dir() and (d / "summary.json").exists()]
                + [f for f in p.glob("*.rrd")]
            )
            if not found:
                if (p / "experiment.json").exists():
                    raise ReportError(f"{p}: a sweep's results: its report is "
                                      f"formation sweep --report {p}")  # fmt: skip
                if (p / "history.npz").exists():
                    raise ReportError(f"{p}: a history.npz without its summary.json")
                raise ReportError(f"{p}: no run folders or recordings in it")
            runs += [load_run(f) for f in found]
        else:
            runs.append(load_run(p))
    runs.sort(key=lambda r: CONTROLLER_ORDER.get(r.controller, 9))
    labels = [r.label for r in runs]
    for r in runs:  # two runs of one controller and seed: their folders tell them apart
        if labels.count(r.label) > 1:
            where = r.source.parent.name if r.source.suffix == ".rrd" else r.source.name
            r.label = f"{r.label[:-1]}, {where})" if r.label.endswith(")") else r.label
    return runs


# -- figures ---------------------------------------------------------------------------------
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower()


def team_error_of(run: Run) -> tuple[np.ndarray, np.ndarray]:
    return run.history["t"], team_error(run.history["errors"])


def fig_pair(runs: list[Run], out: Path) -> Path:
    """The paper's Fig. 2/3: per run a column, trajectories above, formation error below."""
    k = len(runs)
    bounds = [trajectory_bounds(r.history, r.obstacles, r.detection_radius, r.robot_radius,
                                r.walls, r.tracks) for r in runs]  # fmt: skip
    aspect = min(map(map_aspect, bounds))  # the tallest map sets the row's height
    map_h = MAP_WIDTH_IN / aspect
    fig, axes = plt.subplots(
        2, k, figsize=(MAP_WIDTH_IN * k, map_h + 4.2), squeeze=False,
        gridspec_kw={"height_ratios": [map_h, 3.0]},
    )  # fmt: skip
    for col, run in enumerate(runs):
        plot_trajectories(
            axes[0, col],
            run.history,
            run.obstacles,
            run.detection_radius,
            run.robot_radius,
            title=f"Trajectories, {run.label}",
            walls=run.walls,
            tracks=run.tracks,
        )
        plot_error(
            axes[1, col],
            run.history,
            run.switches,
            title=f"Formation error, {run.label}",
            colour=colour(col),
            reference=run.reference,
        )
    fig.tight_layout(rect=(0, footnote(fig, notes_of(runs)), 1, 1))
    path = out / "fig2_fig3.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig_compare(runs: list[Run], out: Path) -> Path:
    """The runs' team formation errors on one axis (log scale)."""
    fig, ax = plt.subplots(figsize=(9, 4))
    for k, run in enumerate(runs):
        t, e = team_error_of(run)
        empty = "" if has_error(run.history) else " (empty)"
        ax.plot(t, e, lw=1.2, color=colour(k), label=run.label + empty)
    if any(has_error(r.history) for r in runs):
        ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("formation error (m)")
    ax.set_title("Formation error: " + " vs ".join(r.label for r in runs))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout(rect=(0, footnote(fig, notes_of(runs)), 1, 1))
    path = out / "formation_error_compare.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _partitions(faults: dict) -> list[dict]:
    return list(faults.get("partitions") or [])


def has_faults(run: Run) -> bool:
    """A run that had faults injected (bus faults, partitions, crashes, pauses), or whose
    receivers dropped messages."""
    bus = (run.summary or {}).get("bus")
    if not bus and not run.faults:
        return False
    dropped = (bus or {}).get("total", {}).get("dropped", 0) or 0
    injected = bool(run.faults) and not run.faults.get("noop", True)
    process = bool(run.faults.get("crashes") or run.faults.get("pauses"))
    return bool(_partitions(run.faults)) or dropped > 0 or injected or process


def _bus_series(run: Run) -> Series:
    """Per link ("src->dst"), the cumulative sent and dropped counts of the recording's bus
    stream (``plots/bus/[<channel>/]<src>_to_<dst>/counts``)."""
    rec = run.recording
    counts = (
        {p: rec.entity(p) for p in rec.under(Paths.BUS) if p.endswith("/counts")} if rec else {}
    )
    return {p.split("/")[-2].replace("_to_", "->"): (e.times, v[:, 0], v[:, 2])
            for p, e in counts.items() if (v := e.scalars()).shape[1] >= 3 and len(v)}  # fmt: skip


def fault_figure_rows(run: Run) -> tuple[list[FaultRow], list[str]]:
    """The faults figure's rows (:func:`dashboards.fault_panel.fault_rows`) over the links the
    run's receivers measured or its faults name; and notes on faults after the run's end."""
    links = dict(((run.summary or {}).get("bus") or {}).get("links") or {})
    named = {f"{s}->{d}" for p in _partitions(run.faults) if isinstance(p.get("links"), list)
             for s, d in p["links"]}  # fmt: skip
    names = set(links) | set(run.faults.get("links") or {}) | named | set(_bus_series(run))
    return fault_rows(run.faults, names, run.duration_s, links)


def fig_faults(run: Run, out: Path) -> Path:
    """Formation error against the injected faults: partitions shaded; per channel and link
    what was injected and what was measured; the dropped fraction over time if recorded."""
    rows, late = fault_figure_rows(run)
    t, e = team_error_of(run)
    return draw_faults(out / f"faults_{_slug(run.label)}.png", run.label, t, e, run.switches,
                       run.faults, rows, run.duration_s, _bus_series(run),
                       late + notes_of([run]))  # fmt: skip


def _error_cell(run: Run, key: str) -> str:
    """The summary's final or rms formation error, else the history's."""
    v = ((run.summary or {}).get("formation_error_m") or {}).get(key)
    if v is None and has_error(run.history):
        e = team_error_of(run)[1]
        e = e[np.isfinite(e)]
        v = float(e[-1]) if key == "final" else float(np.sqrt(np.mean(e**2)))
    return "" if v is None or not np.isfinite(v) else f"{v:.4f}"


def write_markdown(runs: list[Run], figures: list[Path], out: Path) -> Path:
    """``figures.md``: the notes first, then the runs in a table and the figures."""
    lines = ["# formation report", ""]
    lines += [f"**Note:** {n}" for n in notes_of(runs)] + ([""] if notes_of(runs) else [])
    lines += ["| run | source | scenario | robots | simulated | complete | final error (m) "
              "| rms (m) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in runs:
        empty = all(v is None for v in r.data_end().values())
        state = "empty" if empty else ("partial" if run_notes(r) else "yes")
        lines.append(f"| {r.label} | {r.source} | {r.scenario or '?'} | {r.n_robots} | "
                     f"{_secs(r.duration_s)} | {state} | {_error_cell(r, 'final')} | "
                     f"{_error_cell(r, 'rms')} |")  # fmt: skip
    lines += ["", *(f"![{f.stem}]({f.name})" for f in figures), ""]
    path = out / "figures.md"
    path.write_text("\n".join(lines))
    return path


def make_report(paths: list[str | Path], out: str | Path | None = None) -> list[Path]:
    """Write the figures of the runs at ``paths`` and ``figures.md`` into ``out``; returns
    their paths (figures.md last)."""
    if out is not None and Path(out).exists() and not Path(out).is_dir():
        raise ReportError(f"--out {out}: is a file, not a folder")
    runs = find_runs(paths)
    if not runs:
        raise ReportError("no runs found")
    first = Path(paths[0])
    out_dir = Path(out) if out is not None else (first if first.is_dir() else first.parent)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = [fig_pair(runs, out_dir)]
    if len(runs) > 1:
        figures.append(fig_compare(runs, out_dir))
    for run in runs:
        if has_faults(run):
            figures.append(fig_faults(run, out_dir))
    return [*figures, write_markdown(runs, figures, out_dir)]
