"""Median cost of one motion-controller step, every controller, in one run.

Each controller steps a single robot in closed loop with the linear plant (the paper's
theta(t) disturbance, a 1 m/s ramp reference), so the estimates and filters work on
realistic signals. Prints the median and the 10-90 % range of ``step`` in microseconds,
the cost of the summary's design section (``design_report``), and, for comparison, the
numpy L1 shipped before issue 8 (``git show 6026dff:agents/l1.py``,
skipped when git or that commit is not available).

Run: ``.venv/bin/python benchmarks/bench_controllers.py [--ticks N]``. A benchmark, not a test.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agents.margins import design_report
from agents.motion import CONTROLLERS, MotionSpec, make_controller
from model.discrete import zoh
from model.robot import PAPER_K, linear_model

ROOT = Path(__file__).resolve().parent.parent

OLD_COMMIT = "6026dff"
TS = 0.005


def closed_loop_inputs(ticks: int) -> list[tuple[list[float], list[float]]]:
    """States and references of an LQR run of one robot under the paper's theta(t)."""
    A, B = linear_model()
    Phi, Gd = zoh(A, B, TS)
    X = np.zeros(6)
    out = []
    for k in range(ticks):
        t = k * TS
        X_ref = [t, 0.0, 1.0, 0.0, 0.3 * math.sin(0.5 * t), 0.15 * math.cos(0.5 * t)]
        v = PAPER_K @ (np.array(X_ref) - X)
        d = np.array(
            [0.1 * math.sin(math.pi / 2 * t) * X[0], 0.5 * math.sin(math.pi / 4 * t) * X[4]]
        )
        out.append((X.tolist(), X_ref))
        X = Phi @ X + Gd @ (v + d)
    return out


def time_steps(step, inputs, as_array: bool = False) -> np.ndarray:
    """Per-call wall time of ``step`` over the inputs, in microseconds."""
    clock = time.perf_counter_ns
    times = np.empty(len(inputs))
    if as_array:
        inputs = [(np.array(X), np.array(R)) for X, R in inputs]
    for i, (X, R) in enumerate(inputs):
        t0 = clock()
        step(X, R)
        times[i] = clock() - t0
    return times / 1e3


def _load_module(name: str, path: Path):
    """Import the file ``path`` as module ``name`` (registered: dataclasses look it up)."""
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def old_l1():
    """The numpy L1 of commit OLD_COMMIT, loaded from git (None if unavailable)."""
    try:
        src = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{OLD_COMMIT}:agents/l1.py"],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        old_design = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{OLD_COMMIT}:agents/design.py"],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    tmp = Path(tempfile.mkdtemp())
    (tmp / "old_design.py").write_text(old_design)
    (tmp / "old_l1.py").write_text(
        src.replace("from agents.design import", "from old_design import")
    )
    _load_module("old_design", tmp / "old_design.py")  # what old_l1 imports
    mod = _load_module("old_l1", tmp / "old_l1.py")
    A, B = linear_model()
    return mod.L1Controller(A, B, PAPER_K, TS, mod.L1Params())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000, help="steps timed per controller")
    args = ap.parse_args()
    inputs = closed_loop_inputs(args.ticks)
    A, B = linear_model()
    rows = []
    for name in CONTROLLERS:
        ctrl = make_controller(MotionSpec(name, A, B, PAPER_K, TS))
        ctrl.reset(inputs[0][0])
        rows.append((name, time_steps(ctrl.step, inputs)))
    old = old_l1()
    if old is not None:
        old.reset(np.array(inputs[0][0]))
        rows.append((f"l1 numpy ({OLD_COMMIT})", time_steps(old.step, inputs, as_array=True)))
    print(f"motion controller step, {args.ticks} ticks each, microseconds")
    print(f"  {'controller':<22} {'median':>8} {'p10':>8} {'p90':>8}")
    for name, t in rows:
        p10, p50, p90 = np.percentile(t, [10, 50, 90])
        print(f"  {name:<22} {p50:8.2f} {p10:8.2f} {p90:8.2f}")
    if old is not None:
        new = np.median(rows[0][1])
        print(f"  l1 now / l1 numpy: {new / np.median(rows[-1][1]):.3f}")
    spec = MotionSpec("l1", A, B, PAPER_K, TS)
    design_report(spec)  # first call: imports
    wall, cpu = [], []
    for _ in range(7):
        t0, c0 = time.perf_counter(), time.process_time()
        design_report(spec)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    print(
        f"design_report (the summary's design section): median {np.median(wall) * 1e3:.1f} ms "
        f"wall, {np.median(cpu) * 1e3:.1f} ms CPU"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
