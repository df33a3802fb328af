"""``formation report``: the paper's figure pair from run folders or recordings alone."""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shutil
import warnings

import matplotlib.image as mpimg
import numpy as np
import pytest

from bus.faults import Crash, FaultConfig, LinkFaults, Partition, Pause, describe
from dashboards import report as report_mod
from dashboards.commands import add_report_parser, cmd_report
from dashboards.fault_panel import fault_rows, link_marks
from dashboards.recorder import Recorder
from dashboards.report import (
    ReportError,
    compare_notes,
    fault_figure_rows,
    find_runs,
    history_from_recording,
    load_run,
    read_recording,
)
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.scenario import load

pytestmark = pytest.mark.timeout(120)

PNG = b"\x89PNG\r\n\x1a\n"


NEAR = [{"center": [7.0, 8.5], "radius_m": 1.0}, {"center": [9.5, 6.5], "radius_m": 1.0}]


def make_run(folder, controller: str, duration: float, faults: FaultConfig | None = None,
             overrides: dict | None = None):  # fmt: skip
    """A short run of the paper's team meeting two obstacles at ~5 s (or ``overrides``')."""
    overrides = {
        "scenario.duration_s": duration,
        "controller.motion": controller,
        "obstacles": NEAR,
        **(overrides or {}),
    }
    sc = load("paper", overrides)
    if faults is not None:
        sc = dataclasses.replace(sc, fault_config=faults)
    folder.mkdir(parents=True)
    rrd, run_id = folder / "recording.rrd", f"report-{controller}"
    with Recorder.for_scenario(rrd, sc, run_id) as recorder:
        result = run_inprocess(sc, 0, telemetry=recorder)  # in this process: no child to start
    result.extra["recording"] = {"run_id": run_id, "path": str(rrd)}  # as formation run's
    summary = summary_mod.build(sc, result, "inprocess", 0)
    summary_mod.write(summary, folder / "summary.json")
    result.history.save(folder / "history.npz")
    return summary, result


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    make_run(root / "pid", "pid", 8.0)  # made first: the report must still put L1 first
    make_run(root / "l1", "l1", 8.0)
    faults = FaultConfig(
        seed=3,
        channels={"share": LinkFaults(loss=0.1)},
        partitions=(Partition(2.0, 3.5, None), Partition(4.5, 6.0, frozenset({("0", "1")}))),
    )
    summary, _ = make_run(root / "faulty" / "l1-faults", "l1", 7.0, faults)
    assert summary["bus"]["total"]["dropped"] > 0
    return root


def report(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    add_report_parser(parser.add_subparsers(dest="command"))
    return cmd_report(parser.parse_args(["report", *argv]))


def check_png(path, min_px: int = 400) -> None:
    assert path.exists(), path
    data = path.read_bytes()
    assert data[:8] == PNG
    assert 20_000 < len(data) < 5_000_000, len(data)
    h, w = mpimg.imread(path).shape[:2]
    assert min(h, w) >= min_px and max(h, w) <= 6000


def test_report_of_l1_and_pid_run_folders(runs, tmp_path, capsys) -> None:
    assert report(str(runs / "l1"), str(runs / "pid"), "--out", str(tmp_path)) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(p.rsplit("/", 1)[-1] for p in printed)
    assert names == ["fig2_fig3.png", "figures.md", "formation_error_compare.png"]
    check_png(tmp_path / "fig2_fig3.png")
    check_png(tmp_path / "formation_error_compare.png", 300)
    h, w = mpimg.imread(tmp_path / "fig2_fig3.png").shape[:2]
    assert w > 1.2 * h  # two columns side by side


def test_report_from_recordings_alone_matches_the_run_folders(runs, tmp_path) -> None:
    for name in ("l1", "pid"):
        rec = read_recording(runs / name / "recording.rrd")
        got = history_from_recording(rec)
        with np.load(runs / name / "history.npz") as want:
            assert np.allclose(got["t"], want["t"])
            for key in ("positions", "slots", "target", "tilt"):
                assert np.allclose(got[key], want[key], atol=1e-5), key  # float32 on the map
            turn = np.angle(np.exp(1j * (got["headings"] - want["headings"])))
            assert np.allclose(turn, 0, atol=1e-5)  # from the arrows: modulo 2 pi
            assert np.allclose(got["errors"], want["errors"], equal_nan=True)
            assert np.array_equal(got["formations"], want["formations"])
    runs_found = find_runs([runs / "pid" / "recording.rrd", runs / "l1" / "recording.rrd"])
    assert [r.controller for r in runs_found] == ["l1", "pid"]
    assert report(*(str(runs / n / "recording.rrd") for n in ("pid", "l1")), "--out",
                  str(tmp_path)) == 0  # fmt: skip
    check_png(tmp_path / "fig2_fig3.png")


def test_report_of_a_folder_of_runs(runs, tmp_path) -> None:
    assert report(str(runs), "--out", str(tmp_path)) == 0
    found = find_runs([runs])
    assert [r.controller for r in found] == ["l1", "pid"]
    check_png(tmp_path / "fig2_fig3.png")


def test_faults_figure_for_a_run_with_injected_faults(runs, tmp_path, capsys) -> None:
    assert report(str(runs / "faulty" / "l1-faults"), "--out", str(tmp_path)) == 0
    out = capsys.readouterr().out
    assert "faults_l1_seed_0.png" in out
    check_png(tmp_path / "faults_l1_seed_0.png", 300)
    run = find_runs([runs / "faulty" / "l1-faults"])[0]
    assert [(p["start_s"], p["end_s"]) for p in run.faults["partitions"]] == [
        (2.0, 3.5),
        (4.5, 6.0),
    ]
    rows, notes = fault_figure_rows(run)
    assert [(r.label, r.loss, r.cuts) for r in rows] == [
        ("sensor: all 3 links", 0.0, ()),  # the partition of every link cuts shares only
        ("command: all 3 links", 0.0, ()),
        ("share: 5 links", 0.1, ((2.0, 3.5),)),  # the channel's loss is drawn
        ("0->1", 0.1, ((2.0, 3.5), (4.5, 6.0))),  # and the partition of its own
    ]
    assert notes == []
    assert rows[0].partitioned == 0 and rows[2].partitioned > 0 and rows[3].partitioned > 0
    series = report_mod._bus_series(run)  # the recorded counts, per link (not per channel)
    assert {"plant->0", "0->plant", "0->1", "2->1"} <= set(series)
    # the faultless runs get no faults figure
    assert report(str(runs / "l1"), "--out", str(tmp_path / "plain")) == 0
    assert not list((tmp_path / "plain").glob("faults_*.png"))


def test_report_of_a_path_without_a_run(tmp_path, capsys) -> None:
    assert report(str(tmp_path)) == 2
    assert "no run folders or recordings" in capsys.readouterr().err
    assert report(str(tmp_path / "missing.rrd")) == 2
    (tmp_path / "experiment.json").write_text("{}")  # a sweep's folder: say where its report is
    assert report(str(tmp_path)) == 2
    assert f"formation sweep --report {tmp_path}" in capsys.readouterr().err
    hist = tmp_path / "hist"
    hist.mkdir()
    (hist / "history.npz").write_bytes(b"")
    assert report(str(hist)) == 2
    assert "a history.npz without its summary.json" in capsys.readouterr().err


def test_report_out_that_is_a_file_is_refused_in_one_line(runs, tmp_path, capsys) -> None:
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    assert report(str(runs / "l1"), "--out", str(a_file)) == 2
    assert capsys.readouterr().err.strip().endswith(f"--out {a_file}: is a file, not a folder")


SEVEN = 7


def seven_robots_summary(faults: FaultConfig) -> dict:
    """A 3 s run's summary of 7 robots on a complete graph: its faults as the summary
    serialises them (bus.faults.describe), what its receivers measured per link."""
    links = {}
    for i in range(SEVEN):
        links[f"plant->{i}"] = {"sent": 600, "dropped": 30, "partitioned": 0}
        links[f"{i}->plant"] = {"sent": 600, "dropped": 0, "partitioned": 0}
        for j in range(SEVEN):
            if i != j:
                links[f"{i}->{j}"] = {"sent": 60, "dropped": 28, "partitioned": 20}
    return {"scenario": "seven", "controller": "l1", "seed": 0, "agents": SEVEN,
            "sim_time_s": 3.0, "formation_period_s": 0.05, "formation_switches": [],
            "faults": describe(faults, 5), "bus": {"links": links, "total": {"dropped": 1}}}  # fmt: skip


def write_run(folder, summary: dict, samples: int = 60) -> None:
    t = np.arange(samples) * 0.05
    n = summary["agents"]
    pos = np.stack([t[:, None] + np.arange(n), np.ones((samples, n))], axis=2)
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text(json.dumps(summary))
    np.savez(folder / "history.npz", t=t, positions=pos, slots=pos, target=pos[:, 0],
             errors=np.full((samples, n), 0.2), headings=np.zeros((samples, n)))  # fmt: skip


def test_the_faults_figure_marks_a_share_only_partition_and_channel_loss(tmp_path) -> None:
    """A partition of "all" links of the share channel cuts no sensor or command link, and
    loss set for a whole channel (--loss, faults.loss, faults.<channel>.loss) is drawn."""
    faults = FaultConfig(
        channels={"sensor": LinkFaults(loss=0.05), "share": LinkFaults(loss=0.2, delay_s=0.02)},
        partitions=(Partition(1.0, 2.0, None, frozenset({"share"})),),
    )
    write_run(tmp_path / "o7", seven_robots_summary(faults))
    run = load_run(tmp_path / "o7")
    marks = {lk: link_marks(run.faults, lk, 3.0) for lk in ("plant->3", "3->plant", "3->5")}
    assert (marks["plant->3"].loss, marks["plant->3"].cuts) == (0.05, ())
    assert marks["3->plant"].configured() == "no faults"
    assert (marks["3->5"].loss, marks["3->5"].delay_s, marks["3->5"].cuts) == (0.2, 0.02,
                                                                               ((1.0, 2.0),))  # fmt: skip
    rows, notes = fault_figure_rows(run)
    assert [(r.label, r.loss, r.delay_s, r.cuts, len(r.links)) for r in rows] == [
        ("sensor: all 7 links", 0.05, 0.0, (), 7),
        ("command: all 7 links", 0.0, 0.0, (), 7),
        ("share: all 42 links", 0.2, 0.02, ((1.0, 2.0),), 42),
    ]
    assert notes == []
    assert rows[0].configured() == "loss 5%" and rows[0].measured() == "dropped 210/4200"
    assert rows[2].configured() == "loss 20%, delay 20 ms, cut 1-2 s"
    assert rows[2].measured() == "dropped 1176/2520 (840 in partitions)"
    path = report_mod.fig_faults(run, tmp_path)
    check_png(path, 300)


def test_the_faults_figure_gives_links_of_their_own_and_processes_their_rows() -> None:
    faults = FaultConfig(
        channels={"share": LinkFaults(loss=0.1)},
        links={("0", "1"): LinkFaults(delay_s=0.05, jitter_s=0.01, jitter="normal")},
        partitions=(Partition(2.0, 2.5, frozenset({("2", "3")})),
                    Partition(2.5, 9.0, None, frozenset({"sensor"})),
                    Partition(5.0, 6.0, None, frozenset({"sensor", "command"}))),
        crashes=(Crash(1, 1.0, 0.5), Crash(4, 4.0)),
        pauses=(Pause(2, 2.8, 1.0),),
    )  # fmt: skip
    s = seven_robots_summary(faults)
    rows, notes = fault_rows(s["faults"], s["bus"]["links"], 3.0, s["bus"]["links"])
    assert [(r.label, r.configured()) for r in rows] == [
        ("sensor: all 7 links", "cut 2.5-3 s"),  # clipped to the run
        ("command: all 7 links", "no faults"),
        ("share: 40 links", "loss 10%"),
        ("0->1", "delay 50 ms, jitter sd 10 ms"),  # its override replaces the channel's loss
        ("2->3", "loss 10%, cut 2-2.5 s"),
        ("agent 1", "crashed 1-1.5 s"),
        ("agent 2", "paused 2.8-3 s"),
    ]
    assert notes == [
        "partition 5-6 s of every command/sensor link: after the run's end (3 s)",
        "crash of agent 4 at 4 s: after the run's end (3 s)",
    ]
    # Links nobody measured: a channel with faults still gets its row.
    rows, _ = fault_rows(s["faults"], [], 3.0)
    assert [(r.label, r.configured()) for r in rows][:2] == [
        ("sensor: every link", "cut 2.5-3 s"),
        ("share: every link", "loss 10%"),
    ]


def record_cut(sc, folder, cut_s: float) -> None:
    """A recording of ``sc`` in which the plant's telemetry stops at ``cut_s`` (what a
    recorder that lost the plant leaves): robots without rows from then on."""
    folder.mkdir(parents=True)
    with Recorder.for_scenario(folder / "cut.rrd", sc, "report-cut") as recorder:

        def sink(msg) -> None:
            if not (msg.source == "plant" and len(msg.times) and msg.times[0] > cut_s):
                recorder.on_telemetry(msg)

        run_inprocess(sc, 0, telemetry=sink)


def test_a_partial_recording_and_an_empty_run_are_reported_without_warnings(runs, tmp_path):
    """`formation report` on a partial recording printed "RuntimeWarning: Mean of empty
    slice" (and drew robots at NaN); an empty run drew empty axes without a word."""
    sc = load("paper", {"scenario.duration_s": 3.0, "obstacles": NEAR})
    record_cut(sc, tmp_path / "cut", 1.5)
    empty = tmp_path / "empty"
    shutil.copytree(runs / "pid", empty)
    (empty / "recording.rrd").unlink()
    with np.load(empty / "history.npz") as z:
        np.savez(empty / "history.npz", **{k: z[k][:0] for k in z.files})
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        warnings.simplefilter("error", UserWarning)
        assert report(str(tmp_path / "cut" / "cut.rrd"), "--out", str(tmp_path / "a")) == 0
        assert report(str(empty), "--out", str(tmp_path / "b")) == 0
    partial = (tmp_path / "a" / "figures.md").read_text()
    # the plant's batches that start by 1.5 s are in (50 ticks, 0.25 s each)
    assert re.search(r"\*\*Note:\*\* L1 \(seed 0\): partial, positions up to t = 1\.(5|6|7)\d s of "
                     r"a 3 s run\n", partial), partial  # fmt: skip
    assert "| partial |" in partial
    check_png(tmp_path / "a" / "fig2_fig3.png")
    told = (tmp_path / "b" / "figures.md").read_text()
    assert "**Note:** PID (seed 0): empty, no positions and no formation error recorded" in told
    assert "| empty |" in told
    check_png(tmp_path / "b" / "fig2_fig3.png")


def test_compared_runs_that_differ_get_one_note(runs, tmp_path, monkeypatch) -> None:
    """An 8 s run and a 7 s run were compared without a word."""
    notes_drawn = []

    def footnote(fig, notes):
        notes_drawn.append(list(notes))
        return original(fig, notes)

    original = report_mod.footnote
    monkeypatch.setattr(report_mod, "footnote", footnote)
    assert report(str(runs / "l1"), str(runs / "faulty" / "l1-faults"), "--out",
                  str(tmp_path)) == 0  # fmt: skip
    note = "the runs differ in duration: L1 (seed 0, l1) 8 s, L1 (seed 0, l1-faults) 7 s"
    md = (tmp_path / "figures.md").read_text()
    assert md.count("differ") == 1 and f"**Note:** {note}" in md
    assert notes_drawn[:2] == [[note], [note]]  # the pair and the comparison say it too
    assert (tmp_path / "faults_l1_seed_0_l1_faults.png").exists()  # the labels tell them apart
    same = find_runs([runs / "l1", runs / "pid"])
    assert compare_notes(same) == []  # same duration, team and scenario: nothing to say
    other = [same[0], dataclasses.replace(same[1], n_robots=1, scenario="solo")]
    assert compare_notes(other) == [
        "the runs differ in team size: L1 (seed 0) 3 robots, PID (seed 0) 1 robot",
        "the runs differ in scenario: L1 (seed 0) paper, PID (seed 0) solo",
    ]


def test_a_recording_cut_in_the_middle_of_a_frame_is_refused_in_one_line(runs, tmp_path, capsys):
    """Half of a recording's bytes (a copy interrupted, a full disk): Rerun cannot decode its
    last frame, so nothing of it is read; the report says so in one line, no traceback."""
    whole = (runs / "l1" / "recording.rrd").read_bytes()
    cut = tmp_path / "half.rrd"
    # Half of the bytes, or one more: a frame boundary can fall on one of two neighbouring
    # bytes, never on both (a frame has a header). It fell on the half once, with the
    # compiled build's other batching, and the rest of the file was read.
    for at in (len(whole) // 2, len(whole) // 2 + 1):
        cut.write_bytes(whole[:at])
        capsys.readouterr()
        if report(str(cut), "--out", str(tmp_path / "figs")) == 2:
            break
    else:
        pytest.fail("neither cut was refused")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"formation report: {cut}: not a readable recording")
    (tmp_path / "junk.rrd").write_text("not a recording\n")
    assert report(str(tmp_path / "junk.rrd"), "--out", str(tmp_path / "figs")) == 2
    assert "junk.rrd: not a readable recording" in capsys.readouterr().err


def test_a_summary_and_a_recording_of_two_runs_are_refused(runs, tmp_path, capsys) -> None:
    """A run with --no-record into an earlier run's folder left its recording.rrd beside the
    new summary.json: the report's table was the new run's, its figure the old one's. A
    folder whose summary and recording are not of one run is refused in one line naming
    both; the .rrd given alone is the recording alone."""
    summary = json.loads((runs / "l1" / "summary.json").read_text())
    other = {**summary, "recording": {**summary["recording"], "run_id": "r-other"}}
    cases = {"unrecorded": ({k: v for k, v in summary.items() if k != "recording"},
                            "says its run was not recorded"),
             "other": (other, "is of run r-other, the recording of run report-l1")}  # fmt: skip
    for name, (mixed, why) in cases.items():
        folder = tmp_path / name
        shutil.copytree(runs / "l1", folder)
        (folder / "summary.json").write_text(json.dumps(mixed))
        assert report(str(folder), "--out", str(tmp_path / f"figs-{name}")) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert err[0].startswith(f"formation report: {folder / 'summary.json'} and "
                                 f"{folder / 'recording.rrd'}: not of one run "
                                 f"(the summary {why})"), err  # fmt: skip
        alone = load_run(folder / "recording.rrd")
        assert alone.summary is None and alone.recording is not None
    assert load_run(runs / "l1").summary == summary  # one run's files: paired as before


def test_an_attached_runs_summary_pairs_with_its_hand_started_recorders_recording(runs, tmp_path):
    """docker-compose.yml: the processes and a recorder started by hand, the launcher
    attached (its summary has no recording section, it started no recorder). The report
    refused the folder ("the summary says its run was not recorded"); the run id the
    summary's processes section names is the recording's: one run."""
    summary = json.loads((runs / "l1" / "summary.json").read_text())
    attached = {k: v for k, v in summary.items() if k != "recording"}
    folder = tmp_path / "compose"
    shutil.copytree(runs / "l1", folder)
    for run_id, paired in (("report-l1", True), ("another", False)):
        (folder / "summary.json").write_text(json.dumps({**attached,
                                                         "processes": {"run_id": run_id}}))  # fmt: skip
        if paired:
            assert load_run(folder).summary["processes"]["run_id"] == "report-l1"
        else:
            with pytest.raises(ReportError, match=r"says its run was not recorded \(run another\)"):
                load_run(folder)


WALL = {"start": [6.0, 1.0], "end": [6.0, 5.0], "thickness_m": 0.3}
MOVING = [
    {"center": [3.0, 9.0], "radius_m": 0.8, "velocity": [0.5, -0.5]},
    {"center": [10.0, 2.0], "radius_m": 0.6, "waypoints": [[10.0, 6.0]], "speeds_m_s": 1.0},
    {"center": [-4.0, 6.0], "radius_m": 0.7},
]


def test_the_report_draws_walls_and_moving_obstacles_tracks(tmp_path, monkeypatch) -> None:
    """The report's figure drew no wall and each moving obstacle as a disc at its start,
    where the run's own trajectories.png drew them: the map is given the recording's walls
    and the tracks of the moving obstacles (velocity, waypoints), from a folder or a .rrd."""
    make_run(tmp_path / "run", "l1", 3.0, overrides={"walls": [WALL], "obstacles": MOVING})
    given = []

    def plot_trajectories(ax, *args, **kwargs):
        given.append(kwargs)
        return original(ax, *args, **kwargs)

    original = report_mod.plot_trajectories
    monkeypatch.setattr(report_mod, "plot_trajectories", plot_trajectories)
    for path in (tmp_path / "run", tmp_path / "run" / "recording.rrd"):
        given.clear()
        assert report(str(path), "--out", str(tmp_path / "figs")) == 0
        (kwargs,) = given
        assert np.asarray(kwargs["walls"]).tolist() == [[6.0, 1.0, 6.0, 5.0, 0.3]]
        tracks = kwargs["tracks"]
        assert sorted(tracks) == [0, 1]  # the two moving ones; the third stands still
        t = load_run(path).history["t"]
        assert len(tracks[0]) == len(t) and np.allclose(tracks[0][0], [3.0, 9.0])
        assert np.allclose(tracks[0][-1], [3.0 + 0.5 * t[-1], 9.0 - 0.5 * t[-1]])
        assert np.allclose(tracks[1][0], [10.0, 2.0]) and tracks[1][-1][1] > 4.0
    check_png(tmp_path / "figs" / "fig2_fig3.png")


def test_a_folder_without_a_recording_is_drawn_with_the_runs_overrides(tmp_path, monkeypatch):
    """Without a recording the map comes from the scenario file the summary names; it once
    left out what the run's flags and --set changed (here a wall), which the summary now
    keeps (``scenario_overrides``)."""
    sc = load("paper", {"scenario.duration_s": 1.0, "walls": [WALL]})
    result = run_inprocess(sc, 0)
    folder = tmp_path / "plain"
    folder.mkdir()
    summary = summary_mod.build(sc, result, "inprocess", 0)
    assert summary["scenario_overrides"] == {"scenario.duration_s": 1.0, "walls": [WALL]}
    summary_mod.write(summary, folder / "summary.json")
    result.history.save(folder / "history.npz")
    given = []
    original = report_mod.plot_trajectories

    def plot_trajectories(ax, *args, **kwargs):
        given.append(kwargs)
        return original(ax, *args, **kwargs)

    monkeypatch.setattr(report_mod, "plot_trajectories", plot_trajectories)
    assert report(str(folder), "--out", str(tmp_path / "figs")) == 0
    assert np.asarray(given[0]["walls"]).tolist() == [[6.0, 1.0, 6.0, 5.0, 0.3]]


def test_a_finished_run_whose_robots_all_fell_is_not_partial(tmp_path) -> None:
    """A complete run whose robots all fell early was "partial, formation error up to t =
    0.00 s of a 2 s run" (its last finite error taken for the end of its data): the falls
    are said apart, and the run is complete, from its folder and from its recording alone."""
    tilted = [
        {"initial_state": [p, 30, 0, 400, psi, 0]} for p, psi in ((2, 20), (1, 10), (-3, -20))
    ]
    summary, _ = make_run(tmp_path / "fell", "l1", 2.0, overrides={"robots": tilted})
    assert summary["complete"] and summary["fallen"] == 3
    for given, out in ((tmp_path / "fell", "a"), (tmp_path / "fell" / "recording.rrd", "b")):
        assert report(str(given), "--out", str(tmp_path / out)) == 0
        told = (tmp_path / out / "figures.md").read_text()
        assert "partial" not in told and "| yes |" in told, told
        assert re.search(r"\*\*Note:\*\* L1 \(seed 0\): all robots fallen from t = 0\.0\d s", told)
