"""The figures drawn by a child process that imported matplotlib while the run went on."""

from __future__ import annotations

import numpy as np

from dashboards.figure_worker import (
    WORKER_FROM_ROBOT_TICKS,
    FigureWorker,
    InlineFigures,
    figure_drawer,
)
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


def test_a_short_run_draws_its_figures_itself_and_a_long_one_starts_the_worker(tmp_path) -> None:
    short = figure_drawer(WORKER_FROM_ROBOT_TICKS - 1)
    assert isinstance(short, InlineFigures)
    assert all(p.is_file() for p in short.draw(history(), SUMMARY, load("paper", {}), tmp_path))
    with figure_drawer(WORKER_FROM_ROBOT_TICKS) as long:
        assert isinstance(long, FigureWorker)
