"""Run the scenes of issue 9 (in process) and print their results table (docs/safety.md).

    .venv/bin/python experiments/scenes.py                      # every scene, figures
    .venv/bin/python experiments/scenes.py head_on corridor     # some of them
    .venv/bin/python experiments/scenes.py --set protocol.safety=none head_on
    .venv/bin/python experiments/scenes.py --file my_scene.toml

For each scene: collisions (contact events), stalls (and robots stalled at the end),
falls, the formation error at the end, the minimum clearance, when the last obstacle or
wall was in any robot's detection range, how long after it every robot was back within
0.5 m of its slot for good ("re-formed"), and the worst robot error from 15 s after it to
the end (the issue's check: < 0.5 m). Figures go to ``--figures`` (docs/figures/scenes/: <scene>.png,
the trajectories, and <scene>_error.png, the formation error).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from formation import summary as summary_mod  # noqa: E402
from formation.inprocess import run_inprocess  # noqa: E402
from formation.scenario import load  # noqa: E402
from formation.scenario.warnings import REFORM_WINDOW_S  # noqa: E402

SCENES = ("head_on", "dense_field", "corridor", "crossing", "waypoints", "eight")
SETTLED_M = 0.5  # m from the slot: re-formed
# s after the last obstacle: every robot within SETTLED_M (issue 9); `formation check` warns
# about a run shorter than the path's last obstacle plus this
AFTER_S = REFORM_WINDOW_S


def last_detection(sc, h: dict) -> float:
    """The last history time at which any robot had an obstacle or a wall in range."""
    w = sc.world
    R = np.asarray(w.detection_radii)[None, :]
    t, pos = h["t"], h["positions"]
    seen = np.zeros(len(t), bool)
    motions = w.obstacle_motions or (None,) * len(w.obstacles)
    for (x, y, r), m in zip(np.asarray(w.obstacles).reshape(-1, 3), motions):
        c = np.array([m.at(float(tk))[:2] for tk in t]) if m is not None else np.array([[x, y]])
        d = np.hypot(pos[..., 0] - c[:, None, 0], pos[..., 1] - c[:, None, 1])
        seen |= (d <= R + r).any(axis=1)
    for (x1, y1, x2, y2), th in zip(np.asarray(w.walls).reshape(-1, 4), w.wall_thickness):
        ab = np.array([x2 - x1, y2 - y1])
        ap = pos - [x1, y1]
        s = np.clip((ap @ ab) / max(ab @ ab, 1e-12), 0, 1)
        d = np.hypot(*(ap - s[..., None] * ab).transpose(2, 0, 1)) - th / 2
        seen |= (d <= R).any(axis=1)
    return float(t[seen][-1]) if seen.any() else math.nan


def row(name: str, sc, s: dict, h: dict, wall: float) -> dict:
    t, err = h["t"], h["errors"]
    t_last = last_detection(sc, h)
    worst = np.nanmax(err, axis=1)
    out = {
        "scene": name,
        "robots": sc.n_agents,
        "collisions": s["collisions"],
        "stalls": len(s["stalls"]),
        "stalled_at_end": s["stalled_at_end"],
        "relaxed": len(s["safety_filter"]["relaxed"]),  # episodes (formation.summary)
        "relaxed_obstacles": sum(e["obstacles"] for e in s["safety_filter"]["relaxed"]),
        "boxed": len(s["safety_filter"]["boxed"]),
        "gave_way": len(s["safety_filter"]["gave_way"]),
        "falls": s["fallen"],
        "final_error_m": s["formation_error_m"]["final"],
        "min_clearance_m": s["min_clearance_m"],
        "last_obstacle_s": t_last,
        "reformed_s": math.nan,
        "worst_after_15s_m": math.nan,
        "wall_s": wall,
    }
    if math.isfinite(t_last):
        bad = np.flatnonzero((t >= t_last) & ~(worst <= SETTLED_M))  # NaN (all down): bad
        if not len(bad):
            out["reformed_s"] = 0.0
        elif bad[-1] + 1 < len(t):
            out["reformed_s"] = float(t[bad[-1] + 1] - t_last)
        after = t >= t_last + AFTER_S
        out["worst_after_15s_m"] = float(worst[after].max()) if after.any() else math.nan
    return out


def table(rows: list[dict]) -> str:
    head = (
        "| scene | robots | collisions | stalls (at end) | falls | final error | min clearance "
        "| last obstacle | re-formed after | worst error 15 s after |"
    )
    lines = [head, "| " + " | ".join(["---"] * 10) + " |"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['robots']} | {r['collisions']} | {r['stalls']} "
            f"({len(r['stalled_at_end'])}) | {r['falls']} | {r['final_error_m']:.3f} m "
            f"| {r['min_clearance_m']:.3f} m | {r['last_obstacle_s']:.1f} s "
            f"| {r['reformed_s']:.1f} s | {r['worst_after_15s_m']:.3f} m |"
        )
    return "\n".join(lines)


def save_figures(h: dict, s: dict, sc, folder: Path) -> list[Path]:
    """``<folder>/<scene>.png`` (the trajectories) and ``<scene>_error.png`` (the formation
    error), as dashboards.figures.run_figures draws them for ``formation run``."""
    import shutil
    import tempfile

    from dashboards.figures import run_figures

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        traj, err = run_figures(h, s, sc, tmp)
        for src, name in ((traj, f"{sc.name}.png"), (err, f"{sc.name}_error.png")):
            out.append(Path(shutil.move(str(src), folder / name)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=list(SCENES))
    ap.add_argument("--file", action="append", default=[], help="a scenario file to run too")
    ap.add_argument("--controller", default=None, help="override the scene's motion controller")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures" / "scenes")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    import tomllib

    overrides = {"controller.motion": args.controller} if args.controller else {}
    for item in args.set:
        key, _, value = item.partition("=")
        try:
            overrides[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            overrides[key] = value
    rows = []
    for name in [*args.scenes, *args.file]:
        sc = load(name, overrides or None)
        seed = sc.seed if args.seed is None else args.seed
        start = time.perf_counter()
        result = run_inprocess(sc, seed)
        wall = time.perf_counter() - start
        s = summary_mod.build(sc, result, "inprocess", seed)
        h = result.history.arrays()
        rows.append(row(sc.name, sc, s, h, wall))
        print(f"{sc.name}: {rows[-1]}", file=sys.stderr)
        if not args.no_figures:
            save_figures(h, s, sc, args.figures)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
