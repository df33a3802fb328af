"""The run's figures drawn by a child process that imports matplotlib while the run goes on.

Importing matplotlib costs about 0.7 s of CPU and drawing the two figures
about 0.5 s: in the command's own process both would come after the
simulation. :class:`FigureWorker` starts ``python -m dashboards.figure_worker``
before the simulation; the child imports :mod:`dashboards.figures` (on the
other core) and waits on its stdin for one pickled job ``(history, summary,
RunInfo, folder)``; it writes the PNGs and prints their paths as one JSON line.
The command's process never imports matplotlib.

A worker that cannot start or that fails is not fatal to the run: the
figures are then drawn in this process (:meth:`FigureWorker.draw` says why on
the log). The overlap needs a second core: a process allowed only one
(:func:`usable_cores`) draws in this process, one interpreter less.
"""

from __future__ import annotations

import json
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

from dashboards.runinfo import RunInfo

ROOT = Path(__file__).resolve().parent.parent
log = logging.getLogger(__name__)


def usable_cores() -> int:
    """The CPUs this process may run on (its affinity, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity on this platform
        return os.cpu_count() or 1


def figure_drawer(cores: int | None = None) -> FigureWorker | InlineFigures:
    """What draws a run's figures: a :class:`FigureWorker` started now if there is a core for
    it (``cores``, default :func:`usable_cores`), else this process. Started before the run's
    set-up, the child has imported matplotlib (0.45 s here) by the time even a short run ends,
    so the worker is never later than drawing here."""
    return FigureWorker() if (usable_cores() if cores is None else cores) >= 2 else InlineFigures()


class InlineFigures:
    """The figures drawn in this process (short runs): the same interface as FigureWorker."""

    def draw(self, h: dict, summary: dict, scenario: Any, out_dir: str | Path) -> list[Path]:
        from dashboards.figures import write_figures

        return write_figures(h, summary, RunInfo.from_scenario(scenario), out_dir)

    def close(self) -> None:
        return None

    def __enter__(self) -> InlineFigures:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


class FigureWorker:
    """A child process, started early, that draws :func:`dashboards.figures.write_figures`."""

    def __init__(self, python: str = sys.executable) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
        # One thread in numpy's BLAS: the child forks to draw (draw_both), and a process
        # forked with a BLAS thread pool running risks a deadlock in the copy.
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        env.setdefault("OMP_NUM_THREADS", "1")
        self._proc: subprocess.Popen[bytes] | None
        try:
            self._proc = subprocess.Popen(
                [python, "-m", "dashboards.figure_worker"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=env,
            )
        except OSError as exc:  # drawn in this process instead
            log.warning("figure worker did not start (%s); drawing in this process", exc)
            self._proc = None

    def draw(self, h: dict, summary: dict, scenario: Any, out_dir: str | Path) -> list[Path]:
        """trajectories.png and formation_error.png of one run, in ``out_dir``."""
        info = RunInfo.from_scenario(scenario)
        job = pickle.dumps((h, summary, info, str(out_dir)), protocol=pickle.HIGHEST_PROTOCOL)
        proc, self._proc = self._proc, None
        if proc is not None:
            out, err = proc.communicate(job)
            if proc.returncode == 0:
                return [Path(p) for p in json.loads(out)]
            why = (err.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
            log.warning("figure worker failed (%s); drawing in this process", why)
        from dashboards.figures import write_figures

        return write_figures(h, summary, info, out_dir)

    def close(self) -> None:
        """Stop the child if no figures were asked of it (an interrupted run)."""
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.kill()
            proc.communicate()

    def __enter__(self) -> FigureWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main() -> int:
    """The child: import matplotlib and draw a first figure while the run goes on, then draw
    the one job read from stdin."""
    from dashboards.figures import warm_up  # the slow part, while the run goes on

    warm_up()
    data = sys.stdin.buffer.read()
    if not data:  # the parent closed without a job (an interrupted run)
        return 0
    h, summary, info, out_dir = pickle.loads(data)
    paths = draw_both(h, summary, info, out_dir)
    sys.stdout.write(json.dumps([str(p) for p in paths]) + "\n")
    return 0


def draw_both(h: dict, summary: dict, info: RunInfo, out_dir: str | Path) -> list[Path]:
    """The two figures side by side on two cores: a forked copy of this process (matplotlib
    imported and warm) draws the formation error while this one draws the trajectories; the
    run waits for both, and its own process is idle by then. Drawn one after the other where
    there is no fork or no second core, or when the copy fails."""
    from dashboards.figures import write_error, write_figures, write_trajectories

    if not hasattr(os, "fork") or usable_cores() < 2:
        return write_figures(h, summary, info, out_dir)
    err = Path(out_dir) / "formation_error.png"
    pid = os.fork()
    if pid == 0:  # the copy: its one figure, then out without running the parent's exit code
        code = 1
        try:
            write_error(h, summary, info, out_dir)
            code = 0
        finally:
            os._exit(code)
    traj = write_trajectories(h, summary, info, out_dir)
    _, status = os.waitpid(pid, 0)
    if status != 0 or not err.exists():
        log.warning("the forked figure drawer failed (status %s); drawing it here", status)
        err = write_error(h, summary, info, out_dir)
    return [traj, err]


if __name__ == "__main__":
    raise SystemExit(main())
