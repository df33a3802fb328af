"""Where ``formation run`` writes: the run folder, the summary, the figures and the
recording, each checked (and its folder made) before the run starts, and refused in one line
naming its flag and path; an earlier run's folder is refused, or with ``--replace`` cleared of
that run's files (formation/cli.py).
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

from bus.security import MANIFEST
from formation.flags import UsageError
from formation.scenario import Scenario


def _writable_folder(path: Path, flag: str) -> Path:
    path = path.resolve()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot create the folder: {exc.strerror}") from None
    if not path.is_dir():
        raise UsageError(f"{flag} {path}: not a folder")
    probe = path / ".formation-write-test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"{flag} {path}: not writable: {exc.strerror}") from None
    return path


# What dashboards.figures.write_figures writes into its folder (--plots, else the run folder).
FIGURES = ("trajectories.png", "formation_error.png")


@dataclass(frozen=True)
class RunOutputs:
    """Where a run writes; every path absolute, checked and its folder made before the run."""

    out: Path  # the run folder: history.npz, and the others' default place
    summary: Path
    plots: Path  # the figures' folder
    record: Path | None  # None: --no-record
    made: tuple[Path, ...] = ()  # the folders made for this run (removed again if it fails)

    def files(self) -> list[tuple[str, Path]]:
        """Every file the run writes, with the flag that places it."""
        files = [("--summary", self.summary), ("--out", self.out / "history.npz")]
        files += [("--plots", self.plots / name) for name in FIGURES]
        return files + ([("--record", self.record)] if self.record is not None else [])


def run_outputs(
    args: argparse.Namespace, scenario: Scenario, seed: int, credentials: str | None = None
) -> RunOutputs:
    """The run's output paths from the flags. Each is checked now, and refused in one line
    naming its flag and path (a file that is a folder, a folder that is a file, two outputs
    on one file, a folder that cannot be made): after the run, the error lost its results."""
    out = (args.out or _new_run_folder(scenario, seed)).resolve()
    # attached: a recorder started with the processes records (the launcher starts none)
    record = None if args.no_record or args.attach else (args.record or out / "recording.rrd")
    record = record.resolve() if record is not None else None
    o = RunOutputs(out, (args.summary or out / "summary.json").resolve(),
                   (args.plots or out).resolve(), record)  # fmt: skip
    for flag, folder in (("--out", o.out), ("--plots", o.plots)):
        if folder.exists() and not folder.is_dir():
            raise UsageError(f"{flag} {folder}: is a file, not a folder")
    seen: dict[Path, str] = {}
    for flag, path in o.files():
        if path.is_dir():
            what = "a .rrd file" if flag == "--record" else "a file"  # the launcher's words
            raise UsageError(f"{flag} {path}: is a folder, not {what}")
        if path.exists() and not os.access(path, os.W_OK):
            raise UsageError(f"{flag} {path}: not writable")
        if path in seen:
            raise UsageError(f"{seen[path]} and {flag}: both would write {path}")
        seen[path] = flag
    if args.summary is not None and not o.summary.parent.is_dir():
        # a file's folder is the user's to make: a typo must not become a tree of folders
        raise UsageError(f"--summary {o.summary}: no folder {o.summary.parent}; make it first")
    if args.replace:
        # The run's own credentials (formation.placement.run_place: --credentials,
        # FORMATION_ZENOH_CREDENTIALS or [bus]) stay.
        _remove_earlier_run(o, args.attach, Path(credentials) if credentials else None)
    _refuse_earlier_run(o)
    # only now made: a path refused above leaves no folder behind
    folders = [("--out", o.out), ("--plots", o.plots), ("--summary", o.summary.parent)]
    made: list[Path] = []
    for flag, folder in folders + ([("--record", record.parent)] if record else []):
        made += [f for f in missing_folders(folder) if f not in made]
        _writable_folder(folder, flag)
    return replace(o, made=tuple(made))


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and its parents that are not there yet, innermost first: what making it
    makes (and a command that fails removes again; formation/sweep/campaign.py too)."""
    out = []
    for p in (folder.resolve(), *folder.resolve().parents):
        if p.exists():
            break
        out.append(p)
    return out


def remove_empty_made(o: RunOutputs) -> None:
    """A run that failed before writing anything leaves no empty folder it made (a refused
    --attach, a lost router); a folder with a file in it (a partial summary) is kept."""
    for folder in sorted(o.made, key=lambda f: len(f.parts), reverse=True):
        try:
            folder.rmdir()  # only if empty
        except OSError:
            pass


def _new_run_folder(scenario: Scenario, seed: int) -> Path:
    """runs/<time>-<scenario>-<controller>-s<seed>, with -2, -3... if a run of the same
    second has it (two runs started at once: an --out of an earlier run is refused)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{stamp}-{scenario.name}-{scenario.controller}-s{seed}"
    out, n = base, 2
    while out.exists():
        out, n = base.with_name(f"{base.name}-{n}"), n + 1
    return out


# What marks a folder as a run's: history.npz is always written into the run folder,
# summary.json by default (a sweep's --out refuses them too: formation/sweep/store.py).
RUN_FILES = ("summary.json", "history.npz")
REPAIRED = "recording.repaired.rrd"  # dashboards.rrd.repair's copy of a cut recording
# What `formation report` writes into a folder it is given (dashboards/report.py).
REPORT_FILES = ("fig2_fig3.png", "formation_error_compare.png", "figures.md")
_EARLIER = (*((name, "an earlier run") for name in (*RUN_FILES, REPAIRED)),
            ("experiment.json", "a sweep"))  # fmt: skip


def _remove_earlier_run(
    o: RunOutputs, keep_recording: bool, credentials: Path | None = None
) -> None:
    """--replace: the files an earlier run wrote into this run's folder (docker-compose.yml's
    coordinator, started again, writes the same folder; its recorder, started with it, has
    begun the new recording there): its summary, history and figures, its recording and
    the repaired copy of it, a report drawn there, and the credentials a --secure run made
    there (not the ones this run is given: compose's are in that folder)."""
    names = [*RUN_FILES, *FIGURES, REPAIRED, *REPORT_FILES]
    for name in names + ([] if keep_recording else ["recording.rrd"]):
        (o.out / name).unlink(missing_ok=True)
    made = o.out / "credentials"
    given = credentials is not None and made.resolve() == credentials.resolve()
    if (made / MANIFEST).is_file() and not given and not made.is_symlink():
        shutil.rmtree(made)


def _refuse_earlier_run(o: RunOutputs) -> None:
    """Refuse a run folder that holds another run's outputs: this run would replace some of
    them and leave the rest (a recording with --no-record, figures with --plots elsewhere),
    and a report of the folder would pair this run's summary with that run's recording.
    Refused rather than cleared: the earlier run's results are not this command's to delete."""
    for name, what in _EARLIER:
        if (o.out / name).exists():
            fix = "give another --out" + ("" if what == "a sweep" else
                                          ", or --replace to remove that run's files")  # fmt: skip
            raise UsageError(f"--out {o.out}: holds {what} ({name}); {fix}")
