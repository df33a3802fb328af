"""Probe the safety layer on obstacle fields the tests and the shipped scenes do not contain
(issue 9, "What will be checked"), in process, and print one table.

    .venv/bin/python experiments/probe_safety.py                  # every case, LQR
    .venv/bin/python experiments/probe_safety.py --jobs 2 --controller l1
    .venv/bin/python experiments/probe_safety.py head_r3 dense_gap13   # some cases
    .venv/bin/python experiments/probe_safety.py --set protocol.cbf.lag_s=0.8   # a variant
    .venv/bin/python experiments/probe_safety.py --set protocol.passage=trail \
        --set switching.avoid=smallest     # ordered passage (it follows the line)
    .venv/bin/python experiments/probe_safety.py --trace 1 45.4 46.3 dense_gap15_j  # robot 1
    .venv/bin/python experiments/probe_safety.py --random 30 --random-seed 6 \
        --trace 0 40.0 41.25 --trace-rows r6_11_dense_n8   # and each barrier row
    .venv/bin/python experiments/probe_safety.py --jobs 2 --random 30 --random-seed 2 \
        --json rows.json      # 30 scenes drawn at random instead (random_cases)
    .venv/bin/python experiments/probe_safety.py --jobs 2 --random 30 --team 4   # 4 robots each

The cases: a head-on obstacle of radius 1-4 m; a U of walls (a trap: the local minimum of
the fields, open towards the team); head-on and offset obstacles approached at
1.5 m/s from headings 60, 120 and 200 degrees; staggered fields whose gaps are barely wider
than a robot's diameter plus twice the filter's margin (1.2 m for the paper's robots);
teams of 5 and 8. Every case is generated in the target's frame (x along its heading) and
turned to the heading, the starts with it. Per case: collisions (contact events), stalls
and robots stalled at the end, falls, the minimum clearance, and the worst robot error
from 15 s after the last obstacle left every robot's detection range to the end (the
issue's check: 0 collisions, none stalled, < 0.5 m). The columns are those of
experiments/scenes.py. A run that ends before its 15 s window opens (a team that waits
leaves the field later than the case's length assumes) runs again, longer, up to 240 s;
``--no-extend`` keeps the cases' lengths.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from experiments.scenes import AFTER_S, row, table  # noqa: E402
from formation import compiled  # noqa: E402
from formation import summary as summary_mod  # noqa: E402
from formation.inprocess import run_inprocess  # noqa: E402
from formation.scenario import load  # noqa: E402
from formation.scenario.overrides import parse_set  # noqa: E402
from formation.scenario.sections import ScenarioError  # noqa: E402

PAPER_STARTS = ((1.9, 0.7), (1.0, -1.5), (-2.8, 1.0))  # the paper's, in the target's frame
ROBOT_R, MARGIN = 0.5, 0.1  # the paper's robot radius, the filter's margin to obstacles
PASSABLE = 2 * (ROBOT_R + MARGIN)  # 1.2 m: a route this wide must be passed

TIMING = """
[scenario]
name = "{name}"
duration_s = {duration}
seed = {seed}
[timing]
control_period_s = 0.005
physics_dt_s = 0.005
formation_period_s = 0.05
[controller]
motion = "{controller}"
[target]
start = [0.0, 0.0]
speed_m_s = {speed}
heading = {heading}
"""
FORMATIONS = """
[formations.triangle]
shape = "wedge"
spacing_m = {spacing}
apex_angle_deg = 120.0
[formations.line]
shape = "line"
spacing_m = 3.0
[switching]
reference = "triangle"
hold_s = 3.0
"""


@dataclass(frozen=True)
class Case:
    """One probe: obstacles (x, y, r) in the target's frame, ``speed`` m/s at ``heading``
    degrees, ``n`` robots; ``duration`` s."""

    name: str
    what: str
    obstacles: tuple[tuple[float, float, float], ...]
    heading: float = 0.0
    speed: float = 1.0
    n: int = 3
    duration: float = 60.0
    walls: tuple[tuple[float, float, float, float], ...] = ()  # x1, y1, x2, y2 (0.2 m thick)


def starts(n: int) -> list[tuple[float, float]]:
    """The paper's three starts, then a scattered block behind the target (2.4 m apart)."""
    if n <= 3:
        return list(PAPER_STARTS[:n])
    out = list(PAPER_STARTS)
    k = 0
    while len(out) < n:
        x, y = -5.0 - 2.4 * (k // 3), (k % 3 - 1) * 2.4 + 0.3 * (k % 2)
        out.append((x, y))
        k += 1
    return out


def staggered(
    x0: float, columns: int, gap: float, r: float, rows: int = 4, seed: int = 0, jitter: float = 0.0
) -> tuple[tuple[float, float, float], ...]:
    """A staggered field: columns of discs of radius ``r`` whose surfaces are ``gap`` apart
    along a column and between neighbouring columns' discs (the diagonal), shifted by
    half a pitch every other column; ``jitter`` m moves each disc at random (never closing
    a gap below ``gap - jitter``)."""  # fmt: skip
    rng = np.random.default_rng(seed)
    pitch = 2 * r + gap  # centre to centre along a column
    dx = math.sqrt(max(pitch**2 - (pitch / 2) ** 2, 0.0))  # diagonal neighbour at pitch too
    out = []
    for c in range(columns):
        offset = 0.0 if c % 2 == 0 else pitch / 2
        m = rows if c % 2 == 0 else rows - 1
        for i in range(m):
            y = (i - (rows - 1) / 2) * pitch + offset
            j = rng.uniform(-jitter / 2, jitter / 2, 2) if jitter else (0.0, 0.0)
            out.append((round(x0 + c * dx + j[0], 3), round(y + j[1], 3), r))
    return tuple(out)


def cases() -> list[Case]:
    out = [
        Case(
            f"head_r{r:g}",
            f"head-on, radius {r:g} m, 1 m/s",
            ((18.0 + r, 0.0, r),),
            duration=50.0 + 2 * r,
        )  # fmt: skip
        for r in (1.0, 2.0, 3.0, 4.0)
    ]
    for h in (60.0, 120.0, 200.0):
        out.append(Case(f"head_r2_h{h:g}_v1.5", f"head-on r 2 m, 1.5 m/s at {h:g} deg",
                        ((28.0, 0.0, 2.0),), heading=h, speed=1.5, duration=45.0))  # fmt: skip
    out.append(Case("offset_h120_v1.5", "r 1-1.5 m offset 1-2.5 m from the path, 1.5 m/s, 120 deg",
                    ((22.0, 1.0, 1.0), (34.0, -2.5, 1.5), (46.0, 1.8, 1.2)),
                    heading=120.0, speed=1.5, duration=55.0))  # fmt: skip
    out.append(Case("offset_h0_v1.5", "r 1-1.5 m offset 1-2.5 m from the path, 1.5 m/s, 0 deg",
                    ((22.0, -1.0, 1.0), (34.0, 2.5, 1.5), (46.0, -1.8, 1.2)),
                    speed=1.5, duration=55.0))  # fmt: skip
    out.append(Case("dense_gap13", f"staggered r 0.8 m, gaps 1.3 m ({PASSABLE:.1f} needed)",
                    staggered(22.0, 4, 1.3, 0.8), duration=70.0))  # fmt: skip
    out.append(Case("dense_gap15_j", "staggered r 0.6 m, gaps 1.5 m +- 0.2 m jitter",
                    staggered(22.0, 5, 1.5, 0.6, rows=5, seed=1, jitter=0.2),
                    duration=70.0))  # fmt: skip
    out.append(Case("dense_gap14_h60", "staggered r 0.8 m, gaps 1.4 m, 60 deg",
                    staggered(22.0, 4, 1.4, 0.8), heading=60.0, duration=70.0))  # fmt: skip
    u = ((24.0, -4.0, 30.0, -4.0), (30.0, -4.0, 30.0, 4.0), (30.0, 4.0, 24.0, 4.0))
    out.append(Case("u_walls", "a U of walls 8 m wide, 6 m deep, open towards the team", (),
                    walls=u, duration=80.0))  # fmt: skip
    out.append(Case("u_walls_h120_v1.5", "the same U, 1.5 m/s at 120 deg", (), walls=u,
                    heading=120.0, speed=1.5, duration=70.0))  # fmt: skip
    out.append(Case("five_head_r2.5", "5 robots, head-on r 2.5 m", ((26.0, 0.0, 2.5),), n=5,
                    duration=65.0))  # fmt: skip
    out.append(Case("five_dense_h200_v1.5", "5 robots, staggered r 0.8 m, gaps 1.6 m, 1.5 m/s",
                    staggered(26.0, 3, 1.6, 0.8), n=5, heading=200.0, speed=1.5,
                    duration=60.0))  # fmt: skip
    out.append(Case("eight_head_r3", "8 robots, head-on r 3 m", ((28.0, 0.0, 3.0),), n=8,
                    duration=75.0))  # fmt: skip
    out.append(Case("eight_dense_gap16", "8 robots, staggered r 0.8 m, gaps 1.6 m",
                    staggered(26.0, 3, 1.6, 0.8), n=8, duration=80.0))  # fmt: skip
    return out


FAMILIES = ("head", "offset", "dense")


def random_cases(count: int, seed: int, team: int | None = None) -> list[Case]:
    """``count`` cases drawn at random (``seed``), the families in turn: a head-on disc of
    radius 1-4 m; three discs of radius 0.8-1.6 m offset up to 2.5 m from the path; a
    staggered field of 2-5 columns whose gaps (1.3-2.0 m, less the jitter, never below
    1.25 m) all pass a robot with the filter's margin. Teams of 3, 5 or 8 at 0.8-1.5 m/s
    from any heading. Each lasts until the target is past the obstacles with the whole
    team, plus 40 s (15 s of the issue's check and 25 s to re-form in). ``team``: every
    scene with that many robots instead (the rest drawn as without it)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        family = FAMILIES[k % len(FAMILIES)]
        n = int(rng.choice((3, 5, 8)))
        n = n if team is None else team
        speed = round(float(rng.uniform(0.8, 1.5)), 2)
        heading = round(float(rng.uniform(0.0, 360.0)), 1)
        if family == "head":
            r = round(float(rng.uniform(1.0, 4.0)), 2)
            obstacles = ((round(18.0 + r + float(rng.uniform(0, 6)), 2),
                          round(float(rng.uniform(-0.5, 0.5)), 2), r),)  # fmt: skip
            what = f"head-on r {r:g} m"
        elif family == "offset":
            obstacles = tuple(
                (round(x + float(rng.uniform(-2, 2)), 2), round(float(rng.uniform(-2.5, 2.5)), 2),
                 round(float(rng.uniform(0.8, 1.6)), 2))
                for x in (22.0, 34.0, 46.0)
            )  # fmt: skip
            what = "three discs offset from the path"
        else:
            gap = float(rng.uniform(1.3, 2.0))
            jitter = float(rng.uniform(0.0, min(0.2, gap - 1.25)))
            r = float(rng.uniform(0.5, 0.9))
            columns, rows = int(rng.integers(2, 6)), int(rng.integers(3, 6))
            obstacles = staggered(24.0, columns, round(gap, 2), round(r, 2), rows=rows,
                                  seed=int(rng.integers(1 << 30)), jitter=round(jitter, 2))  # fmt: skip
            what = f"staggered {columns}x{rows}, r {r:.2f} m, gaps {gap:.2f} m +- {jitter:.2f}"
        end = max(x + r for x, _, r in obstacles)
        duration = round(end / speed + 1.5 * (n - 1) / speed + 40.0)
        out.append(Case(f"r{seed}_{k:02d}_{family}_n{n}", what, obstacles, heading=heading,
                        speed=speed, n=n, duration=float(duration)))  # fmt: skip
    return out


def toml(case: Case, controller: str, seed: int) -> str:
    """The case as a scenario file: everything turned to ``case.heading``."""
    a = math.radians(case.heading)
    c, s = math.cos(a), math.sin(a)

    def turn(x: float, y: float) -> str:
        return f"[{c * x - s * y:.3f}, {s * x + c * y:.3f}]"

    text = TIMING.format(name=case.name, duration=case.duration, seed=seed,
                         controller=controller, speed=case.speed, heading=case.heading)  # fmt: skip
    for x, y in starts(case.n):
        text += (f"[[robots]]\ninitial_state = [0, 0, 0, 0, {case.heading}, 0]\n"
                 f"position = {turn(x, y)}\n")  # fmt: skip
    for x, y, r in case.obstacles:
        text += f"[[obstacles]]\ncenter = {turn(x, y)}\nradius_m = {r}\n"
    for x1, y1, x2, y2 in case.walls:
        text += f"[[walls]]\nstart = {turn(x1, y1)}\nend = {turn(x2, y2)}\n"
    if case.n > 3:
        text += FORMATIONS.format(spacing=4.0 if case.n <= 5 else 3.0)
    return text


@contextmanager
def traced(robot: int, t0: float, t1: float, out=sys.stderr, show_rows: bool = False):
    """Print robot ``robot``'s reference chain at every protocol tick from ``t0`` to ``t1`` s:
    position, heading, the filtered and the wanted heading reference, p_dot, the speed
    reference, p_ref - p, the command V, the filter's mode and smallest barrier, the
    navigator's mode, and the speed interval of the barrier rows along the heading (the
    round-4 traces of docs/safety.md). With ``show_rows``, also every barrier row of the filter
    along the heading: its object (O obstacle, R robot, F fallen, I inert, W wall; id),
    hard (h) or shared (s), a . heading, b and the bound b / a it sets on the speed (the
    round-15 traces). Wraps RobotAgent.step while the block runs."""
    from agents.agent import RobotAgent
    from agents.safety import speed_interval
    from model.robot import P_DOT, PSI, P

    step = RobotAgent.step

    def traced_step(self, tick, t, reading, members):
        result = step(self, tick, t, reading, members)
        if (self.id == robot and t0 <= t <= t1 and reading is not None
                and tick % self.cfg.formation_every == 0):  # fmt: skip
            X, ref, safe = reading.state[2:], self.X_ref, self.safe
            rows = safe.rows
            lo, hi = (speed_interval([r[:2] for r in rows], [r[2] for r in rows], X[PSI],
                                     safe.n_hard) if rows else (-math.inf, math.inf))  # fmt: skip
            res, nav = safe.result, safe.nav_result
            print(f"t={t:7.3f} p=({reading.state[0]:6.2f},{reading.state[1]:6.2f}) "
                  f"psi={math.degrees(X[PSI]):7.1f} ref={math.degrees(ref[PSI]):7.1f} "
                  f"want={math.degrees(self.psi_ref):7.1f} p_dot={X[P_DOT]:5.2f} "
                  f"v_ref={ref[P_DOT]:5.2f} p_ref-p={ref[P] - X[P]:5.2f} "
                  f"V=({self.V[0]:5.2f},{self.V[1]:5.2f}) "
                  f"{res.mode if res else '-'} h={res.min_barrier if res else math.inf:.3f} "
                  f"{nav.mode if nav else '-'} rows={len(rows)} along psi [{lo:.2f}, {hi:.2f}]",
                  file=out)  # fmt: skip
            if show_rows and res is not None:
                print("   " + _rows_along(res, safe.objs, X[PSI]), file=out)
        return result

    RobotAgent.step = traced_step
    try:
        yield
    finally:
        RobotAgent.step = step


def scenario(case: Case, controller: str, seed: int, overrides: dict):
    """The case loaded as a scenario, with ``overrides`` (dotted keys) applied."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{case.name}.toml"
        path.write_text(toml(case, controller, seed))
        return load(path, overrides)


EXTEND_MAX_S = 240.0  # s: the longest a run is extended to (--extend)


def inconclusive(r: dict) -> bool:
    """No contact and no fall, and the run ended before the 15 s window opened (NaN there):
    a team that waits leaves the field later than the case's length assumes, and a robot
    stalled at such a run's end may still be on its way through."""
    return not (r["collisions"] or r["falls"]) and math.isnan(r["worst_after_15s_m"])


def run_case(args: tuple[Case, str, int, bool, dict, bool]) -> dict:
    """One case; with ``extend``, a run that ends before its window is run again longer
    (the same run, further: in process it is deterministic) up to EXTEND_MAX_S."""
    case, controller, seed, contacts, overrides, extend = args
    duration = case.duration
    while True:
        sc = scenario(case, controller, seed, {"scenario.duration_s": duration, **overrides})
        start = time.perf_counter()
        result = run_inprocess(sc, seed)
        wall = time.perf_counter() - start
        s = summary_mod.build(sc, result, "inprocess", seed)
        out = row(case.name, sc, s, result.history.arrays(), wall)
        out["duration_s"] = sc.duration
        if not (extend and inconclusive(out) and duration < EXTEND_MAX_S):
            break
        last = out["last_obstacle_s"]  # the run's end when a robot still sees one
        duration = min(EXTEND_MAX_S, max(1.5 * duration, last + AFTER_S + 10.0))
        print(f"{case.name}: ended before its window; again, {duration:.0f} s long",
              file=sys.stderr, flush=True)  # fmt: skip
    print(f"{case.name}: {out}", file=sys.stderr, flush=True)
    if contacts:
        for e in result.world_stats.events:
            if e.kind == "collision":
                print(f"{case.name}: contact t={e.t:.3f} s robot {e.robot} {e.other_kind} "
                      f"{e.other} at {e.speed:.2f} m/s", file=sys.stderr, flush=True)  # fmt: skip
    return out


def _rows_along(result, objs, heading: float) -> str:
    """The filter's rows along ``heading``, one item each (see :func:`traced`)."""
    c, s = math.cos(heading), math.sin(heading)
    letters, items = _kind_letters(), []
    for (ax, ay), bk, o, sh in zip(result.A, result.b, objs, result.row_shared()):
        a = ax * c + ay * s
        if abs(a) > 1e-9:
            bound = f"{'<=' if a > 0 else '>='} {bk / a:+.2f}"
        else:  # across the heading: any speed meets it, or none does
            bound = "any" if bk >= 0 else "none"
        items.append(f"{letters.get(int(o[5]), '?')}{int(o[6])}{'s' if sh else 'h'}"
                     f" a={a:+.2f} b={bk:+.2f} {bound}")  # fmt: skip
    return "; ".join(items)


def _kind_letters() -> dict[int, str]:
    from agents.safe_motion import INERT_ROBOT
    from agents.safety import FALLEN_ROBOT, OBSTACLE, ROBOT
    from model.geometry import WALL

    return {OBSTACLE: "O", ROBOT: "R", FALLEN_ROBOT: "F", INERT_ROBOT: "I", WALL: "W"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help="case names (default: all)")
    ap.add_argument("--controller", default="lqr", choices=("lqr", "l1", "pid"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--print-toml", metavar="CASE", help="print one case's scenario file")
    ap.add_argument("--contacts", action="store_true",
                    help="print every contact event (time, robot, what, approach speed)")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key in every case, e.g. protocol.turn_guard=none")  # fmt: skip
    ap.add_argument("--random", type=int, default=0, metavar="N",
                    help="N cases drawn at random instead of the fixed ones (see --random-seed)")  # fmt: skip
    ap.add_argument("--random-seed", type=int, default=1)
    ap.add_argument("--team", type=int, default=None, metavar="N",
                    help="with --random: every scene with N robots (2-20)")  # fmt: skip
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--no-extend", dest="extend", action="store_false",
                    help="keep every case's own length: a run that ends before its 15 s "
                         "window is inconclusive (by default it runs again longer, up to "
                         f"{EXTEND_MAX_S:.0f} s, unless --set gives scenario.duration_s)")  # fmt: skip
    ap.add_argument("--trace", nargs=3, metavar=("ROBOT", "T0", "T1"), type=float,
                    help="print one robot's reference chain every protocol tick (runs in this "
                         "process)")  # fmt: skip
    ap.add_argument("--trace-rows", action="store_true",
                    help="with --trace: also each barrier row along the heading (object, "
                         "hard or shared, a, b, bound)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.team is not None and not (args.random and 2 <= args.team <= 20):
        print("--team: needs --random, and 2-20 robots", file=sys.stderr)
        return 2
    drawn = random_cases(args.random, args.random_seed, args.team) if args.random else cases()
    every = {c.name: c for c in drawn}
    try:
        overrides = dict(parse_set(item) for item in args.set)
        if overrides:  # a wrong key or value: one line now, not a traceback per worker
            scenario(next(iter(every.values())), args.controller, args.seed, overrides)
    except ScenarioError as e:
        print(e, file=sys.stderr)
        return 2
    if args.print_toml:
        print(toml(every[args.print_toml], args.controller, args.seed))
        return 0
    unknown = [n for n in args.cases if n not in every]
    if unknown:
        print(f"unknown case(s) {', '.join(unknown)}; known: {', '.join(every)}",
              file=sys.stderr)  # fmt: skip
        return 2
    chosen = [every[n] for n in args.cases] if args.cases else list(every.values())
    extend = args.extend and "scenario.duration_s" not in overrides
    jobs = [(c, args.controller, args.seed, args.contacts, overrides, extend) for c in chosen]
    if args.trace:
        if argv is not None and compiled.running_compiled():  # called from code
            print(f"--trace wraps RobotAgent.step, which the compiled build does not allow: "
                  f"run with {compiled.ENV}=0", file=sys.stderr)  # fmt: skip
            return 2
        compiled.run_sources_instead("--trace wraps RobotAgent.step")  # this command, again
        robot, t0, t1 = args.trace
        with traced(int(robot), t0, t1, show_rows=args.trace_rows):
            rows = [run_case(j) for j in jobs]
    elif args.jobs > 1:
        from multiprocessing import Pool

        with Pool(args.jobs) as pool:
            rows = pool.map(run_case, jobs, chunksize=1)
    else:
        rows = [run_case(j) for j in jobs]
    print(table(rows))
    bad = [r["scene"] for r in rows if r["collisions"] or r["stalled_at_end"] or r["falls"]
           or not r["worst_after_15s_m"] < 0.5]  # fmt: skip
    print(f"\n{len(rows) - len(bad)}/{len(rows)} pass" + (f"; failing: {', '.join(bad)}"
                                                          if bad else ""))  # fmt: skip
    longer = [r["scene"] for r in rows if r["duration_s"] > every[r["scene"]].duration]
    if longer:
        print(f"  {len(longer)} ran longer than their case's length, to their window "
              f"({', '.join(longer)}; --no-extend keeps the lengths)")  # fmt: skip
    short = [r["scene"] for r in rows if r["scene"] in bad and inconclusive(r)]
    if short:
        print(f"  of the failing, {len(short)} ended before their 15 s window opened, so "
              f"they are inconclusive ({', '.join(short)}): run them longer, e.g. --set "
              f"scenario.duration_s=240")  # fmt: skip
    if args.random:
        for family in FAMILIES:
            mine = [r["scene"] for r in rows if f"_{family}_" in r["scene"]]
            print(f"  {family}: {sum(m not in bad for m in mine)}/{len(mine)} pass")
    if args.json:
        import json

        args.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
