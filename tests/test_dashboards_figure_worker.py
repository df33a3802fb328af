"""The figures drawn by a child process that imported matplotlib while the run went on."""

from __future__ import annotations

import numpy as np

from dashboards.figure_worker import FigureWorker, InlineFigures, figure_drawer, usable_cores
from formation.scenario import load


def history(k: int = 40, n: int = 3) -> dict:
    path = np.stack([np.linspace(0, 20, k), np.linspace(0, 20, k)], axis=1)
    pos = path[:, None, :] + np.array([[0.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])[None, :n]
    return {"t": np.linspace(0, 10, k), "positions": pos, "target": path,
            "errors": np.full((k, n), 0.1), "slots": pos}  # fmt: skip


SUMMARY = {"controller": "l1", "seed": 0, "formation_switches": [{"t": 5.0, "to": "line"}]}


def test_the_worker_writes_both_figures_in_its_own_process(tmp_path) -> None:
    with FigureWorker() as worker:
        child = worker._proc
        paths = worker.draw(history(), SUMMARY, load("paper", {}), tmp_path)
    assert [p.name for p in paths] == ["trajectories.png", "formation_error.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert child is not None and child.returncode == 0  # drawn by the child, which has exited


def test_a_worker_that_cannot_start_leaves_the_drawing_to_this_process(tmp_path) -> None:
    worker = FigureWorker(python=str(tmp_path / "no-such-python"))
    paths = worker.draw(history(), SUMMARY, load("paper", {}), tmp_path)
    assert all(p.is_file() for p in paths)


def test_a_worker_closed_without_a_job_exits(tmp_path) -> None:
    worker = FigureWorker()
    child = worker._proc
    worker.close()
    assert child is not None and child.poll() is not None
    assert not list(tmp_path.iterdir())


def test_one_core_draws_the_figures_itself_and_two_start_the_worker(tmp_path) -> None:
    one = figure_drawer(cores=1)
    assert isinstance(one, InlineFigures)
    assert all(p.is_file() for p in one.draw(history(), SUMMARY, load("paper", {}), tmp_path))
    with figure_drawer(cores=2) as two:
        assert isinstance(two, FigureWorker)
    assert usable_cores() >= 1


def test_the_figures_module_puts_matplotlibs_kwdoc_back() -> None:
    import matplotlib.artist
    from matplotlib.lines import Line2D

    import dashboards.figures  # noqa: F401  (its import skips the set() documentation)

    assert "linewidth" in matplotlib.artist.kwdoc(Line2D)


def test_the_two_figures_drawn_on_two_cores_are_the_ones_drawn_one_after_the_other(
    tmp_path, monkeypatch
) -> None:
    """draw_both forks a copy for the error figure: the same PNG bytes as drawn here, and a
    copy that fails leaves its figure to this process."""
    import os

    import dashboards.figure_worker as fw
    import dashboards.figures as figures
    from dashboards.runinfo import RunInfo

    info = RunInfo.from_scenario(load("paper", {}))
    drawn = InlineFigures().draw(history(), SUMMARY, load("paper", {}), tmp_path / "here")
    expected = [p.read_bytes() for p in drawn]
    monkeypatch.setattr(fw, "usable_cores", lambda: 2)
    paths = fw.draw_both(history(), SUMMARY, info, tmp_path / "forked")
    assert [p.read_bytes() for p in paths] == expected

    parent, real = os.getpid(), figures.write_error

    def fails_in_the_copy(*args):
        if os.getpid() != parent:
            raise RuntimeError("the copy fails")
        return real(*args)

    monkeypatch.setattr(figures, "write_error", fails_in_the_copy)
    paths = fw.draw_both(history(), SUMMARY, info, tmp_path / "retried")
    assert [p.read_bytes() for p in paths] == expected
