"""Cost of the safety layer: small-QP solvers, the CBF filter, contacts, navigation.

Prints, measured in this one run on this machine:

* **solvers** on the safety filter's problem, min |V - V_nom|^2 s.t. A V <= b with
  2 variables and 1-20 constraints (random barrier rows, about half active): time per
  solve (median, p99, including each solver's own Python set-up for that call), the
  largest disagreement with the reference solution, and, in a fresh process that
  has numpy imported as a robot process has, the import time, the RSS the solver adds
  and whether it pulls in scipy. Solvers that are not installed are listed as such.
* **filter**: ``agents.safety.SafetyFilter.filter`` per agent per protocol tick, for 3,
  8 and 20 sensed objects, nominal command safe (fast path) and unsafe (QP);
* **navigation**: ``agents.navigation.Navigator.step`` per agent per protocol tick;
* **contacts**: ``plant.contacts.ContactResolver.resolve`` per plant step for 3 and 50
  robots with 10 obstacles and 4 walls, nobody touching and with contacts;
* **world**: ``plant.world.World.step`` for the paper's three robots (its scalar path with
  the clearances as the broad phase), nothing near and one robot pressed on an obstacle;
* **run**: the paper's scenario in process (``formation.inprocess.run_inprocess``) with the
  safety layer on (``cbf`` + ``gap``, the defaults) and off (``none`` + ``none``),
  interleaved, their wall times and ratio; and, in one run with it on, the time spent in
  the safety layer per protocol tick per agent (``SafeMotion.plan``) and per control tick
  (``SafeMotion.clip_speed``).

Run: ``.venv/bin/python benchmarks/bench_safety.py [--quick] [--only run]``. A benchmark,
not a test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


# -- the problems --------------------------------------------------------------------------
def problems(m: int, count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``count`` feasible problems (V_nom (2,), A (m, 2), b (m,)) shaped like barrier rows.

    Rows a = -n (n: unit normals from the objects around the robot), b set so that a
    random point V0 with |V0| <= 0.5 is feasible; V_nom up to 2 m/s points anywhere, so
    some constraints are active at the optimum and others not.
    """
    rng = np.random.default_rng([seed, m])
    out = []
    for _ in range(count):
        ang = rng.uniform(-np.pi, np.pi, m)
        A = -np.stack([np.cos(ang), np.sin(ang)], axis=1)
        V0 = rng.uniform(-0.5, 0.5, 2)
        b = A @ V0 + rng.uniform(0.0, 1.0, m)
        V_nom = rng.uniform(-2.0, 2.0, 2)
        out.append((V_nom, A, b))
    return out


# -- solver adapters: each returns V (2,) or None if it failed -----------------------------------
H2 = np.eye(2)


def _quadprog() -> Callable:
    import quadprog

    def solve(V_nom, A, b):
        return quadprog.solve_qp(H2, V_nom, np.ascontiguousarray(-A.T), -b)[0]

    return solve


def _daqp() -> Callable:
    import daqp

    def solve(V_nom, A, b):
        x, _, flag, _ = daqp.solve(H2, -V_nom, A, b, np.full(len(b), -1e30))
        return x if flag >= 1 else None

    return solve


def _osqp() -> Callable:
    import osqp
    from scipy import sparse

    P = sparse.csc_matrix(H2)

    def solve(V_nom, A, b):
        m = osqp.OSQP()
        m.setup(
            P=P,
            q=-V_nom,
            A=sparse.csc_matrix(A),
            l=np.full(len(b), -np.inf),
            u=b,
            verbose=False,
            eps_abs=1e-9,
            eps_rel=1e-9,
            polishing=False,
        )
        return m.solve().x

    return solve


def _clarabel() -> Callable:
    import clarabel
    from scipy import sparse

    P = sparse.csc_matrix(H2)
    settings = clarabel.DefaultSettings()
    settings.verbose = False

    def solve(V_nom, A, b):
        cones = [clarabel.NonnegativeConeT(len(b))]
        s = clarabel.DefaultSolver(P, -V_nom, sparse.csc_matrix(A), b, cones, settings)
        return np.array(s.solve().x)

    return solve


def _proxsuite() -> Callable:
    import proxsuite

    def solve(V_nom, A, b):
        r = proxsuite.proxqp.dense.solve(
            H2, -V_nom, None, None, A, np.full(len(b), -1e20), b, eps_abs=1e-9
        )
        return r.x

    return solve


def _piqp() -> Callable:
    import piqp

    def solve(V_nom, A, b):
        s = piqp.DenseSolver()
        s.settings.verbose = False
        s.setup(np.asfortranarray(H2), -V_nom, None, None, np.asfortranarray(A), None, b)
        s.solve()
        return s.result.x

    return solve


def _qpsolvers(backend: str) -> Callable:
    def make():
        import qpsolvers

        def solve(V_nom, A, b):
            return qpsolvers.solve_qp(H2, -V_nom, A, b, solver=backend)

        return solve

    return make


# name: (modules a call needs, adapter factory)
SOLVERS: dict[str, tuple[str, Callable]] = {
    "quadprog": ("quadprog", _quadprog),
    "daqp": ("daqp", _daqp),
    "osqp": ("osqp,scipy.sparse", _osqp),
    "clarabel": ("clarabel,scipy.sparse", _clarabel),
    "proxsuite": ("proxsuite", _proxsuite),
    "piqp": ("piqp", _piqp),
    "qpsolvers(daqp)": ("qpsolvers", _qpsolvers("daqp")),
    "qpsolvers(quadprog)": ("qpsolvers", _qpsolvers("quadprog")),
}

_PROBE = r"""
import json, sys, time
import numpy as np
def rss():
    for line in open('/proc/self/status'):
        if line.startswith('VmRSS'):
            return int(line.split()[1]) / 1024
before = rss()
t = time.perf_counter()
import importlib
for name in sys.argv[1].split(','):
    importlib.import_module(name)
t = time.perf_counter() - t
print(json.dumps({"import_s": t, "rss_mb": rss() - before, "scipy": "scipy" in sys.modules}))
"""


def probe_import(modules: str) -> dict | None:
    """Import time, RSS added and scipy pulled in, in a fresh process with numpy loaded.

    ``modules``: comma-separated, what one solve needs (OSQP and Clarabel take scipy
    sparse matrices)."""
    r = subprocess.run(
        [sys.executable, "-c", _PROBE, modules], capture_output=True, text=True, timeout=120
    )
    if r.returncode != 0:
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def reference(V_nom, A, b) -> np.ndarray:
    """The exact solution by enumeration (2 variables: vertices and edges), for checking."""
    best, best_cost = None, np.inf
    cands = [V_nom]
    for i in range(len(b)):  # projections on each constraint line
        a = A[i]
        cands.append(V_nom - (a @ V_nom - b[i]) / (a @ a) * a)
        for j in range(i + 1, len(b)):  # pairwise intersections
            M = np.array([A[i], A[j]])
            if abs(np.linalg.det(M)) > 1e-12:
                cands.append(np.linalg.solve(M, [b[i], b[j]]))
    for c in cands:
        if (A @ c <= b + 1e-9).all():
            cost = float((c - V_nom) @ (c - V_nom))
            if cost < best_cost:
                best, best_cost = c, cost
    return best


def bench_solvers(sizes: list[int], count: int) -> None:
    print("\n== small-QP solvers: 2 variables, m constraints (time per solve, us) ==")
    sets = {m: problems(m, count) for m in sizes}
    refs = {m: [reference(*p) for p in sets[m]] for m in sizes}
    header = f"{'solver':<22}" + "".join(f"{'m=' + str(m):>16}" for m in sizes)
    print(header + f"{'max err':>10}{'import ms':>11}{'RSS MB':>8}{'scipy':>7}")
    for name, (module, factory) in SOLVERS.items():
        try:
            solve = factory()
        except ImportError:
            print(f"{name:<22}not installed")
            continue
        cells, err = [], 0.0
        for m in sizes:
            times = []
            for p, ref in zip(sets[m], refs[m]):
                t = time.perf_counter()
                x = solve(*p)
                times.append(time.perf_counter() - t)
                err = max(err, np.inf if x is None else float(np.abs(np.asarray(x) - ref).max()))
            times = np.array(times) * 1e6
            cells.append(f"{np.median(times):7.1f}/{np.percentile(times, 99):6.1f}")
        info = probe_import(module) or {}
        print(
            f"{name:<22}"
            + "".join(f"{c:>16}" for c in cells)
            + f"{err:>10.1e}{1e3 * info.get('import_s', np.nan):>11.1f}"
            + f"{info.get('rss_mb', np.nan):>8.1f}{str(info.get('scipy', '?')):>7}"
        )
    print("(cells: median/p99 us; max err: |V - exact| over all problems; import and RSS")
    print(" in a fresh python with numpy already imported)")


def _per_call(fn: Callable, repeat: int) -> tuple[float, float]:
    """Median and p99 of one call's wall time, us."""
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    times = np.array(times) * 1e6
    return float(np.median(times)), float(np.percentile(times, 99))


def _field(rng: np.random.Generator, k: int, half: float) -> np.ndarray:
    return np.column_stack([rng.uniform(-half, half, (k, 2)), rng.uniform(0.5, 1.5, k)])


def bench_filter(repeat: int) -> None:
    from agents.safety import ROBOT, SafetyFilter, Sensed

    print("\n== safety filter: SafetyFilter.filter, per agent per protocol tick (us) ==")
    rng = np.random.default_rng(1)
    f = SafetyFilter(0.5)
    print(f"{'objects':>8}{'safe (fast path)':>22}{'filtered (QP)':>22}{'speed_interval':>18}")
    for k in (3, 8, 20):
        ang = rng.uniform(-np.pi, np.pi, k)
        dist = rng.uniform(1.6, 3.5, k)
        centres = np.column_stack([dist * np.cos(ang), dist * np.sin(ang)])
        kinds = np.where(np.arange(k) % 3 == 0, ROBOT, 0)
        objects = Sensed(
            centres,
            np.full(k, 0.5),
            rng.normal(scale=0.3, size=(k, 2)),
            kinds,
            np.arange(k),
            np.where(kinds == ROBOT, 0.5, 1.0),
        )

        unsafe = 1.5 * centres[np.argmin(dist)] / dist.min()  # straight at it
        v = np.zeros(2)
        safe = np.zeros(2)  # standing still among static objects out of reach
        objects = Sensed(
            centres, objects.radii, np.zeros((k, 2)), kinds, objects.ids, objects.share
        )
        assert not f.filter(np.zeros(2), v, safe, objects).active
        res = f.filter(np.zeros(2), v, unsafe, objects)
        assert res.active
        a = _per_call(partial(f.filter, np.zeros(2), v, safe, objects), repeat)
        b = _per_call(partial(f.filter, np.zeros(2), v, unsafe, objects), repeat)
        c = _per_call(partial(res.speed_interval, 0.3), repeat)
        print(
            f"{k:>8}{a[0]:>13.1f} (p99 {a[1]:4.0f}){b[0]:>13.1f} (p99 {b[1]:4.0f})"
            f"{c[0]:>9.1f} (p99 {c[1]:3.0f})"
        )


def _navigation_step(nav, objects, walls) -> Callable[[], None]:
    """One protocol tick of a robot blocked by ``objects`` on its way to a slot 10 m ahead."""
    goal, gv, t = np.array([10.0, 0.0]), np.array([1.0, 0.0]), [0.0]

    def step() -> None:
        t[0] += 0.05
        nav.step(t[0], np.zeros(2), np.zeros(2), np.array([1.0, 0.0]), goal, gv, objects, walls)

    return step


def bench_navigation(repeat: int) -> None:
    from agents.navigation import Navigator
    from agents.safety import Sensed

    print("\n== navigation: Navigator.step, per agent per protocol tick (us) ==")
    rng = np.random.default_rng(2)
    for k, walls in ((3, 0), (10, 0), (10, 2)):
        centres = rng.uniform(1.0, 4.0, (k, 2)) * [1, 0.5]
        objects = Sensed(
            centres, np.full(k, 0.8), np.zeros((k, 2)), np.zeros(k, int), np.arange(k), np.ones(k)
        )
        w = np.array([[0, 0.0, 2.0, 5.0, 2.0, 0.2], [1, 0.0, -2.0, 5.0, -2.0, 0.2]])[:walls]
        a = _per_call(_navigation_step(Navigator(0, 0.5), objects, w), repeat)
        print(f"{k} discs, {walls} walls: {a[0]:.1f} us (p99 {a[1]:.0f})")
    # A grid route (round 6), planned only while a robot is boxed in: the pocket of a
    # staggered field (discs r 0.8 m, surfaces 1.6 m apart) with teammates in two gaps.
    from agents.route import grid_route

    pitch = 3.2
    discs = [
        (c * 2.77 - 4.0, (i - 1.5 + 0.5 * (c % 2)) * pitch) for c in range(4) for i in range(4)
    ]
    centres = np.array(discs + [(0.4, 0.0), (-1.4, 3.2)])
    radii = np.array([0.8 + 0.55] * len(discs) + [0.5 + 0.55] * 2)
    start = time.perf_counter()
    grid_route((-1.25, 1.6), (-15.0, 1.0), centres, radii)  # the first: imports scipy.sparse
    first = time.perf_counter() - start
    a = _per_call(
        partial(grid_route, (-1.25, 1.6), (-15.0, 1.0), centres, radii), max(repeat // 20, 20)
    )
    print(f"grid route (agents/route.py, 12 m square, 0.1 m cells, {len(centres)} discs): "
          f"{a[0] / 1e3:.2f} ms a plan (p99 {a[1] / 1e3:.1f}; the first {first * 1e3:.0f} ms)")  # fmt: skip


def bench_contacts(repeat: int) -> None:
    from plant.contacts import ContactResolver

    print("\n== contacts: ContactResolver.resolve, per plant step (us) ==")
    rng = np.random.default_rng(3)
    walls = np.array(
        [[-30, -30, 30, -30], [30, -30, 30, 30], [30, 30, -30, 30], [-30, 30, -30, -30.0]]
    )
    for n in (3, 50):
        obstacles = _field(rng, 10, 25.0)
        # Robots on a grid 2.5 m apart, away from the obstacles: nobody touches.
        side = int(np.ceil(np.sqrt(n)))
        grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
        pos = grid * 2.5 - side * 1.25
        clear = (
            np.hypot(*(pos[:, None] - obstacles[None, :, :2]).transpose(2, 0, 1))
            > obstacles[:, 2] + 0.6
        )
        obstacles = obstacles[clear.all(axis=0)]
        psi = rng.uniform(-np.pi, np.pi, n)
        v = np.full(n, 1.0)
        step = 0.005 * v[:, None] * np.column_stack([np.cos(psi), np.sin(psi)])
        r = ContactResolver(np.full(n, 0.5), walls)
        quiet = _per_call(partial(r.resolve, pos, pos + step, psi, v, obstacles), repeat)
        # Half the robots pressed into a neighbour or an obstacle.
        pressed = pos.copy()
        pressed[1::2] = pressed[0::2][: len(pressed[1::2])] + [0.99, 0.0]
        r2 = ContactResolver(np.full(n, 0.5), walls)
        busy = _per_call(partial(r2.resolve, pressed, pressed + step, psi, v, obstacles), repeat)
        print(
            f"{n:>3} robots, {len(obstacles)} obstacles, 4 walls: nobody touching {quiet[0]:7.1f}"
            f" (p99 {quiet[1]:5.0f}); {n // 2} pairs touching {busy[0]:7.1f} (p99 {busy[1]:5.0f})"
        )


def bench_world(repeat: int) -> None:
    from formation.scenario import load
    from plant.world import World

    print("\n== world: World.step, the paper's 3 robots (us per control tick) ==")
    cfg = load("paper").world
    for what, shift in (
        ("nothing near (the broad phase only)", None),
        ("one robot pressed on an obstacle", 0),
    ):
        w = World(cfg)
        w.reset(0)
        if shift is not None:  # robot 0 against obstacle 0, driven into it
            x, y, r = cfg.obstacles[0]
            w.S[0, :2] = (x - r - 0.5 - 1e-4, y)
            w.S[0, 6] = 0.0
        torques = np.zeros((3, 2))
        torques[0] = (0.3, 0.3) if shift is not None else (0.0, 0.0)
        a = _per_call(partial(w.step, torques), repeat)
        print(f"{what:<40}{a[0]:8.1f} (p99 {a[1]:5.0f})  collisions {w.stats.collisions}")


def bench_run(repeats: int, duration: float) -> None:
    """The paper's scenario with the safety layer on and off, interleaved."""
    from agents import safe_motion
    from formation.inprocess import run_inprocess
    from formation.scenario import load

    print(f"\n== run: the paper's scenario in process, {duration:g} s, L1 (wall s) ==")
    on = load("paper", {"scenario.duration_s": duration})
    off = on.with_overrides({"protocol.safety": "none", "protocol.navigation": "none"})
    times = {"on": [], "off": []}
    for _ in range(repeats):
        for name, sc in (("off", off), ("on", on)):
            t = time.perf_counter()
            run_inprocess(sc, 0)
            times[name].append(time.perf_counter() - t)
    m = {k: float(np.median(v)) for k, v in times.items()}
    print(f"off {m['off']:.2f} s, on {m['on']:.2f} s (medians of {repeats}); on / off = "
          f"{m['on'] / m['off']:.3f}; runs: off {[round(x, 2) for x in times['off']]}, "
          f"on {[round(x, 2) for x in times['on']]}")  # fmt: skip
    # Where the time goes with it on: the layer's own calls, timed inside one run.
    from formation import compiled

    if compiled.running_compiled():  # a compiled class cannot be wrapped
        print(f"  the layer's own calls: not timed (a compiled class cannot be wrapped; run with "
              f"{compiled.ENV}=0)")  # fmt: skip
        return
    spent = {"plan": [0.0, 0], "clip_speed": [0.0, 0]}
    originals = {k: getattr(safe_motion.SafeMotion, k) for k in spent}

    def timed(name):
        fn = originals[name]

        def wrapper(self, *a, **kw):
            t = time.perf_counter()
            out = fn(self, *a, **kw)
            spent[name][0] += time.perf_counter() - t
            spent[name][1] += 1
            return out

        return wrapper

    for k in spent:
        setattr(safe_motion.SafeMotion, k, timed(k))
    try:
        t = time.perf_counter()
        run_inprocess(on, 0)
        wall = time.perf_counter() - t
    finally:
        for k, fn in originals.items():
            setattr(safe_motion.SafeMotion, k, fn)
    total = spent["plan"][0] + spent["clip_speed"][0]
    for k, (s, n) in spent.items():
        print(f"  SafeMotion.{k}: {n} calls, {1e6 * s / max(n, 1):.1f} us per call")
    print(
        f"  the safety layer: {total:.2f} s of {wall:.2f} s ({100 * total / wall:.1f} %, "
        "timer overhead included)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument(
        "--only", choices=("solvers", "filter", "navigation", "contacts", "world", "run")
    )
    ap.add_argument("--repeats", type=int, default=3, help="runs of each in the run benchmark")
    ap.add_argument("--duration", type=float, default=90.0, help="seconds of the paper's run")
    args = ap.parse_args()
    count = 200 if args.quick else 1000
    # How fast this machine is now (it is often shared): one small numpy call.
    probe = np.ones(3)
    ref = _per_call(partial(np.hypot, probe, probe), 5000)
    print(f"reference: np.hypot on (3,) arrays takes {ref[0]:.2f} us here now (about 0.7 us idle)")
    if args.only in (None, "solvers"):
        bench_solvers([1, 2, 5, 10, 20], count)
    if args.only in (None, "filter"):
        bench_filter(count)
    if args.only in (None, "navigation"):
        bench_navigation(count)
    if args.only in (None, "contacts"):
        bench_contacts(count)
    if args.only in (None, "world"):
        bench_world(count)
    if args.only in (None, "run"):
        bench_run(args.repeats, args.duration)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
