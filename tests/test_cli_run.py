"""``formation run``'s set-up (formation/cli.py _run): what it says before a run starts (the
scenario's warnings, what an in-process run does not use), where it writes (every output path
checked first, printed absolute) and --attach's run id."""

from __future__ import annotations

import json
import os

import pytest

from formation import cli
from formation.cli import main


@pytest.fixture
def no_run(monkeypatch):
    """The decisions before a run only: the run itself (with its figure worker) not made."""
    monkeypatch.setattr(cli, "_run_drawing", lambda *a: 0)
    for name in [k for k in os.environ if k.startswith("FORMATION_ZENOH_")]:
        monkeypatch.delenv(name)


@pytest.mark.parametrize("mode", ["inprocess", "processes"])
def test_a_run_prints_the_warnings_of_check_before_it_starts(tmp_path, capsys, no_run, mode):
    """``formation check`` warned about robots starting overlapping; ``formation run`` said
    nothing and reported the collisions afterwards."""
    argv = ["run", "paper", "--mode", mode, "--set", "robot.radius_m=0.6", "--no-record",
            "--out", str(tmp_path / "r")]  # fmt: skip
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines() == [
        "formation run: warning: robots 0 and 1 start overlapping (0.17 m)"
    ]
    assert captured.out == ""
    assert main(["run", "paper", "--mode", mode, "--no-record", "--out", str(tmp_path / "p")]) == 0
    assert capsys.readouterr().err == ""  # the paper's starts are clear


def test_an_in_process_run_says_which_runtime_keys_it_does_not_use(tmp_path, capsys, no_run):
    """[runtime] keys other than the clock (the processes' pacing, deadlines, watchdog) were
    ignored in process without a word; clock = "lockstep" is what it does, so it says nothing."""
    argv = ["run", "paper", "--mode", "inprocess", "--no-record", "--out", str(tmp_path / "r"),
            "--set", "runtime.deadline_s=5", "--set", "runtime={watchdog_s=40}"]  # fmt: skip
    assert main(argv) == 0
    assert capsys.readouterr().err.strip().splitlines() == [
        "formation run: [runtime] deadline_s, watchdog_s: not used, an in-process run is "
        "lock-step, with no clock, deadline or watchdog (--mode processes uses them)"
    ]
    assert main([*argv[:7], "--clock", "lockstep"]) == 0
    assert capsys.readouterr().err == ""
    assert main([*argv[:7], "--mode", "processes", "--set", "runtime.deadline_s=5"]) == 0
    assert capsys.readouterr().err == ""  # processes use it
    # the pacing of a realtime clock, asked of a lock-step one, does nothing as processes too
    assert main([*argv[:7], "--mode", "processes", "--set", "runtime.realtime_speed=0.5"]) == 0
    assert ('warning: runtime.realtime_speed: not used, only clock = "realtime" is paced'
            in capsys.readouterr().err)  # fmt: skip


def test_a_file_asking_for_realtime_is_told_it_is_not_used_in_process(tmp_path, capsys, no_run):
    """Not refused (the same file runs as processes), said: only --clock realtime, asked on
    the command line, is refused."""
    from formation.scenario import SCENARIO_DIR

    p = tmp_path / "rt.toml"
    p.write_text((SCENARIO_DIR / "paper.toml").read_text() + '\n[runtime]\nclock = "realtime"\n')
    assert main(["run", str(p), "--mode", "inprocess", "--no-record", "--out",
                 str(tmp_path / "r")]) == 0  # fmt: skip
    assert capsys.readouterr().err.strip().splitlines() == [
        "formation run: [runtime] clock: not used, an in-process run is lock-step, with no "
        "clock, deadline or watchdog (--mode processes uses them)"
    ]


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


def test_attach_takes_the_run_id_of_its_credentials(tmp_path, monkeypatch):
    """The refusal of --attach without --run-id is only for a run id nobody can know: the
    run's credentials name it, and the launcher is called with them."""
    from bus import keys
    from bus.security import RunCredentials
    from formation import launcher

    for name in [k for k in os.environ if k.startswith("FORMATION_ZENOH_")]:
        monkeypatch.delenv(name)
    creds = RunCredentials.create(tmp_path / "creds", "byhand7", [keys.LAUNCHER])
    called = []

    class LaunchedError(Exception):
        pass

    def launched(scenario, opts, progress=None):
        called.append(opts.place.credentials_run)
        raise LaunchedError

    monkeypatch.setattr(launcher, "run_processes", launched)
    with pytest.raises(LaunchedError):
        main(["run", "paper", "--attach", "--credentials", str(creds.folder), "--no-record",
              "--duration", "2", "--out", str(tmp_path / "r")])  # fmt: skip
    assert called == ["byhand7"]


def test_a_summary_in_a_missing_folder_is_refused_before_the_run(tmp_path, capsys, no_run):
    """``--summary /nonexistent/dir/s.json`` ran and made /nonexistent/dir/ (a typo became a
    tree of folders); refused in one line naming the flag and path, nothing made."""
    out, summary = tmp_path / "r", tmp_path / "no" / "such" / "s.json"
    argv = ["run", "paper", "--mode", "inprocess", "--no-record", "--out", str(out)]
    assert main([*argv, "--summary", str(summary)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"formation run: --summary {summary}: no folder {summary.parent}; make it first"
    ]
    assert not (tmp_path / "no").exists() and not out.exists()
    (tmp_path / "no").mkdir()  # its folder there: the summary goes in it
    assert main([*argv, "--summary", str(tmp_path / "no" / "s.json")]) == 0


def test_a_folder_of_an_earlier_run_is_refused(tmp_path, capsys):
    """A second run into the first's --out with --no-record left the first run's
    recording.rrd beside the new summary.json, and ``formation report`` drew the old run with
    the new one's table; the folder is refused before the run, the earlier run kept whole."""
    out = tmp_path / "r1"
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.2", "--quiet", "--out"]
    assert main([*argv, str(out)]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert {"summary.json", "history.npz", "recording.rrd"} <= set(before)
    capsys.readouterr()
    assert main([*argv, str(out), "--no-record", "--duration", "0.1"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"formation run: --out {out}: holds an earlier run (summary.json); give another --out, "
        "or --replace to remove that run's files"
    ]
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "experiment.json").write_text("{}")
    assert main([*argv, str(sweep), "--no-record"]) == 2
    assert "holds a sweep (experiment.json); give another --out" in capsys.readouterr().err


def test_two_runs_of_one_second_get_folders_of_their_own(tmp_path, monkeypatch):
    """The default folder is stamped to the second: the second run gets ``-2`` rather than
    the first run's folder (which it would now be refused)."""
    import formation.cli as cli_mod

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli_mod.time, "strftime", lambda fmt: "20261214-101010")
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.05", "--quiet", "--no-record"]
    assert main(argv) == 0 and main(argv) == 0
    made = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert made == ["20261214-101010-paper-l1-s0", "20261214-101010-paper-l1-s0-2"]
    assert all((tmp_path / "runs" / m / "summary.json").exists() for m in made)


def test_replace_clears_an_earlier_runs_files_but_an_attached_runs_recording(tmp_path, capsys):
    """docker-compose.yml's coordinator, started again, writes the same folder: --replace
    removes the earlier run's files first (the recording too, but not for --attach, where
    the recorder started with the processes is writing the new one there)."""
    from formation import run_outputs as outputs_mod

    out = tmp_path / "r1"
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.2", "--quiet", "--out"]
    assert main([*argv, str(out)]) == 0
    first = (out / "summary.json").read_text()
    assert main([*argv, str(out), "--no-record", "--duration", "0.1", "--replace"]) == 0
    assert (out / "summary.json").read_text() != first and not (out / "recording.rrd").exists()
    # attached: the recording is the recorder's
    (out / "recording.rrd").write_bytes(b"the recorder's")
    o = outputs_mod.RunOutputs(out, out / "summary.json", out, None)
    outputs_mod._remove_earlier_run(o, keep_recording=True)
    assert (out / "recording.rrd").read_bytes() == b"the recorder's"
    assert not (out / "summary.json").exists() and not (out / "history.npz").exists()
    # what else an earlier run left there: a repaired recording, a report, the credentials
    # a --secure run made there (all of it stayed beside the new run's summary)
    leftovers = ["recording.repaired.rrd", "fig2_fig3.png", "formation_error_compare.png",
                 "figures.md"]  # fmt: skip
    for name in leftovers:
        (out / name).write_bytes(b"the earlier run's")
    (out / "credentials").mkdir()
    (out / "credentials" / "credentials.json").write_text("{}")
    assert main([*argv, str(out), "--no-record", "--duration", "0.1", "--replace"]) == 0
    assert not any((out / name).exists() for name in [*leftovers, "credentials"])
    # ... but not the credentials this run is given (docker-compose.yml's are in the folder)
    (out / "credentials").mkdir()
    (out / "credentials" / "credentials.json").write_text("{}")
    outputs_mod._remove_earlier_run(o, True, out / "credentials")
    assert (out / "credentials" / "credentials.json").exists()
    # a repaired recording alone is an earlier run's: refused without --replace
    (out / "recording.repaired.rrd").write_bytes(b"cut")
    for name in ("summary.json", "history.npz"):
        (out / name).unlink(missing_ok=True)
    capsys.readouterr()
    assert main([*argv, str(out), "--no-record", "--duration", "0.1"]) == 2
    assert "holds an earlier run (recording.repaired.rrd)" in capsys.readouterr().err
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "experiment.json").write_text("{}")
    capsys.readouterr()
    assert main([*argv, str(sweep), "--no-record", "--replace"]) == 2  # a sweep is not a run
    assert "holds a sweep (experiment.json); give another --out" in capsys.readouterr().err


def test_replace_keeps_the_credentials_the_environment_gives(tmp_path, monkeypatch):
    """FORMATION_ZENOH_CREDENTIALS naming <out>/credentials: --replace removed them, and the
    run then failed for want of them (the --credentials flag was the only one looked at);
    the run's place (formation.placement.run_place) names them now, however given."""
    from bus.security import RunCredentials, team_roles
    from formation import cli as cli_mod
    from formation.run_outputs import run_outputs

    out = tmp_path / "r1"
    RunCredentials.create(out / "credentials", "rr1", team_roles(3, recorder=False))
    (out / "summary.json").write_text("{}")
    monkeypatch.setenv("FORMATION_ZENOH_CREDENTIALS", str(out / "credentials"))
    monkeypatch.setenv("FORMATION_ZENOH_ROLE", "launcher")
    args = cli_mod.build_parser().parse_args(
        ["run", "paper", "--mode", "processes", "--no-record", "--replace", "--out", str(out)]
    )
    sc = cli_mod.scenario_from_args(args)
    place = cli_mod._run_place(args, sc)
    run_outputs(args, sc, 0, place.credentials)
    assert (out / "credentials" / "credentials.json").exists()
    assert not (out / "summary.json").exists()


class _Spy:
    """Every recorder child ``formation run`` starts early (dashboards.pipe_recorder)."""

    def __init__(self, monkeypatch) -> None:
        from dashboards import pipe_recorder

        self.children: list = []
        spy = self

        class Child(pipe_recorder.RecorderChild):
            def __init__(self, *a, **kw) -> None:
                super().__init__(*a, **kw)
                spy.children.append(self)

        monkeypatch.setattr(pipe_recorder, "RecorderChild", Child)


def test_an_in_process_recording_starts_its_recorder_child_first(tmp_path, monkeypatch):
    """The child that imports Rerun is started before the scenario is even read, and records
    the run; nothing is started for a run without a recording."""
    spy = _Spy(monkeypatch)
    argv = ["run", "paper", "--mode", "inprocess", "--duration", "0.2", "--quiet"]
    assert main([*argv, "--no-record", "--out", str(tmp_path / "n")]) == 0
    assert spy.children == []
    assert main([*argv, "--out", str(tmp_path / "r")]) == 0
    (child,) = spy.children
    assert child.taken and child.proc.wait(60) == 0  # the recorder took it, and closed it
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["recording"]["complete"] and summary["recording"]["exit_code"] == 0


@pytest.mark.parametrize("stop", ["refusal", "ctrl-c"])
def test_a_run_that_does_not_record_stops_its_early_recorder_child(
    tmp_path, monkeypatch, capfd, stop
):
    """A refused scenario, or Ctrl-C before the run: the early child is killed and reaped,
    and says nothing (nor does it leave a file)."""
    spy = _Spy(monkeypatch)
    argv = ["run", "paper", "--mode", "inprocess", "--out", str(tmp_path / "r")]
    if stop == "refusal":
        assert main([*argv, "--set", "scenario.duration_s=-1"]) == 2
        want = "formation run: "
    else:

        def interrupted(args):
            raise KeyboardInterrupt

        monkeypatch.setattr(cli, "scenario_from_args", interrupted)
        assert main(argv) == 130
        want = "formation run: interrupted"
    (child,) = spy.children
    assert child.proc.returncode is not None  # reaped: killed before it took a header
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(want)
    assert not (tmp_path / "r" / "recording.rrd").exists()


def test_which_command_lines_start_the_recorder_child_first():
    ok = ["run", "paper", "--mode", "inprocess"]
    assert cli._records_in_process(ok) and cli._records_in_process(["run", "--mode=inprocess"])
    assert cli._records_in_process([*ok, "--record", "x.rrd", "--view"])
    for argv in ([*ok, "--no-record"], [*ok, "--no-rec"], [*ok, "-h"], ["run", "paper"],
                 ["check", "paper", "--mode", "inprocess"]):  # fmt: skip
        assert not cli._records_in_process(argv)
