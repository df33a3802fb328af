"""``formation report``: the paper's figure pair from run folders or recordings alone."""

from __future__ import annotations

import argparse
import dataclasses

import matplotlib.image as mpimg
import numpy as np
import pytest

from bus.faults import FaultConfig, LinkFaults, Partition
from dashboards.commands import add_report_parser, cmd_report
from dashboards.recorder import Recorder
from dashboards.report import find_runs, history_from_recording, read_recording
from formation import summary as summary_mod
from formation.inprocess import run_inprocess
from formation.scenario import load

pytestmark = pytest.mark.timeout(120)

PNG = b"\x89PNG\r\n\x1a\n"


NEAR = [{"center": [7.0, 8.5], "radius_m": 1.0}, {"center": [9.5, 6.5], "radius_m": 1.0}]


def make_run(folder, controller: str, duration: float, faults: FaultConfig | None = None):
    """A short run of the paper's team meeting two obstacles at ~5 s."""
    overrides = {
        "scenario.duration_s": duration,
        "controller.motion": controller,
        "obstacles": NEAR,
    }
    sc = load("paper", overrides)
    if faults is not None:
        sc = dataclasses.replace(sc, fault_config=faults)
    folder.mkdir(parents=True)
    with Recorder.for_scenario(folder / "recording.rrd", sc, f"report-{controller}") as recorder:
        result = run_inprocess(sc, 0, telemetry=recorder)  # in this process: no child to start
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
    assert names == ["fig2_fig3.png", "formation_error_compare.png"]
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
    # the faultless runs get no faults figure
    assert report(str(runs / "l1"), "--out", str(tmp_path / "plain")) == 0
    assert not list((tmp_path / "plain").glob("faults_*.png"))


def test_report_of_a_path_without_a_run(tmp_path, capsys) -> None:
    assert report(str(tmp_path)) == 2
    assert "no run folders or recordings" in capsys.readouterr().err
    assert report(str(tmp_path / "missing.rrd")) == 2
