"""``formation run``'s set-up (formation/cli.py _run): what it says before a run starts (the
scenario's warnings, what an in-process run does not use), where it writes (every output path
checked first, printed absolute) and --attach's run id."""

from __future__ import annotations

from formation import cli
from formation.cli import main


def test_output_paths_are_checked_before_the_run(tmp_path, capsys, monkeypatch):
    """``--summary DIR`` raised IsADirectoryError after the run (no summary, no history);
    the run is never started, and no folder is made for it."""

    def no_run(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(cli, "_run_with_progress", no_run)
    (tmp_path / "sc").mkdir()
    out = tmp_path / "r"
    argv = ["run", "paper", "--mode", "inprocess", "--no-record", "--out", str(out)]
    assert main([*argv, "--summary", str(tmp_path / "sc")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"formation run: --summary {tmp_path.resolve() / 'sc'}: is a folder, not a file"
    ]
    assert not out.exists()


def test_figures_are_printed_absolute(tmp_path, capsys, monkeypatch):
    """``--plots figs`` printed ``figs/trajectories.png``, every other path absolute."""
    monkeypatch.chdir(tmp_path)
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.1", "--no-record",
            "--out", "run", "--plots", "figs"]  # fmt: skip
    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    figures = next(line for line in lines if line.startswith("  figures: "))
    paths = figures.removeprefix("  figures: ").split(", ")
    names = ["trajectories.png", "formation_error.png"]  # cli.FIGURES, written out
    assert paths == [str(tmp_path.resolve() / "figs" / name) for name in names]
    assert all((tmp_path / "figs" / name).is_file() for name in names)
    assert tuple(names) == cli.FIGURES  # what run checks up front is what is drawn
    summary = next(line for line in lines if line.startswith("  summary: "))
    assert summary == f"  summary: {tmp_path.resolve() / 'run' / 'summary.json'}"
