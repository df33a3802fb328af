"""L1, PID, LQR and DOB on a scenario with actuation delay: rms_steady, max tilt, torque rms.

The in-process runner with two substitutions, until the runtime has per-channel command
delays of its own: every robot's controller is built from a :class:`MotionSpec` with the
parameters given here, and the world holds each wheel command for ``--delays`` extra
control periods (a delay line in front of ``World.step``) and clips it to the wheel
torque limit. Prints mean and 95 % interval (t distribution) over the seeds.

Run: ``.venv/bin/python benchmarks/compare_controllers.py --seeds 20 --delays 0 1 2``
(``--model nonlinear --theta-scale 2`` for the nonlinear model with twice the paper's
theta amplitudes; ``--l1-k 60 70 --l1-gamma 5000 1000`` to vary the L1). A benchmark,
not a test.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

import agents.agent
import formation.inprocess as inprocess
from agents.dob import DOBParams
from agents.l1 import L1Params
from agents.motion import LegacyController, MotionSpec, PIDGains, make_controller
from formation.scenario import load
from formation.summary import error_stats, team_error
from plant.uncertainty import ThetaTerm
from plant.world import World

ROOT = Path(__file__).resolve().parent.parent


def delayed_world(delay: int, torque_max: float, log: list):
    """A World whose step applies the command of ``delay`` periods ago, clipped per wheel."""

    class DelayedWorld(World):
        def reset(self, seed):
            self._line = deque(np.zeros((self.config.n_robots, 2)) for _ in range(delay))
            return super().reset(seed)

        def step(self, torques):
            self._line.append(np.clip(np.asarray(torques, dtype=float), -torque_max, torque_max))
            applied = self._line.popleft()
            log.append(applied.copy())
            return super().step(applied)

    return DelayedWorld


def run_one(job: dict) -> dict:
    """One run: controller, seed, delay and parameters in ``job``; metrics out."""
    sc = load(job["scenario"])
    if job["duration"]:
        sc = dataclasses.replace(sc, duration=job["duration"])
    world = sc.world
    if job["model"] != world.model or job["theta_scale"] != 1.0:
        unc = world.uncertainty
        theta = tuple(
            ThetaTerm(t.state, t.channel, t.amplitude * job["theta_scale"], t.omega, t.phase)
            for t in unc.theta
        )
        world = dataclasses.replace(
            world, model=job["model"], uncertainty=dataclasses.replace(unc, theta=theta)
        )
        sc = dataclasses.replace(sc, world=world)
    torque_max = job["torque_max"]
    spec_args = {
        "l1": L1Params(**job["l1"]),
        "pid": PIDGains(**job["pid"]),
        "dob": DOBParams(**job["dob"]),
        "wheel_torque_max": torque_max,
    }
    name = job["controller"]

    def factory(_name, A, B, K, Ts, _l1, _pid):
        return LegacyController(make_controller(MotionSpec(name, A, B, K, Ts, **spec_args)))

    log: list = []
    agents.agent.make_controller = factory
    inprocess.World = delayed_world(job["delay"], torque_max, log)
    try:
        sc = dataclasses.replace(
            sc, agents=[dataclasses.replace(a, controller=name) for a in sc.agents]
        )
        r = inprocess.run_inprocess(sc, job["seed"])
    finally:
        inprocess.World = World
    h = r.history.arrays()
    stats = error_stats(h["t"], team_error(h["errors"]), sc.steady_window)
    torques = np.array(log)
    return {
        **{k: job[k] for k in ("controller", "seed", "delay", "label")},
        "rms_steady": stats["rms_steady"],
        "max_tilt_deg": float(np.degrees(np.nanmax(np.abs(h["tilt"])))),
        "torque_rms": float(np.sqrt(np.mean(torques**2))),
        "torque_peak": float(np.abs(torques).max()),
        "falls": r.world_stats.falls,
        "wall_s": r.wall_time,
    }


def interval(x: list[float]) -> tuple[float, float]:
    """Mean and half-width of the 95 % t interval."""
    a = np.asarray(x, dtype=float)
    if len(a) < 2:
        return float(a.mean()), float("nan")
    t975 = {2: 12.71, 3: 4.30, 4: 3.18, 5: 2.78, 10: 2.26, 20: 2.09, 30: 2.05}
    t = t975.get(len(a), 2.0 if len(a) > 30 else 2.1)
    return float(a.mean()), float(t * a.std(ddof=1) / math.sqrt(len(a)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controllers", nargs="+", default=["l1", "pid", "lqr", "dob"])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--model", default="linear", choices=("linear", "nonlinear"))
    ap.add_argument("--theta-scale", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--torque-max", type=float, default=15.0)
    ap.add_argument("--l1-k", type=float, nargs=2, default=None)
    ap.add_argument("--l1-gamma", type=float, nargs=2, default=None)
    ap.add_argument("--l1-adapt-w", type=int, default=None, choices=(0, 1))
    ap.add_argument("--dob-bandwidth", type=float, nargs=2, default=None)
    ap.add_argument("--pid", type=float, nargs=6, default=None, help="kp0 kp1 ki0 ki1 kd0 kd1")
    ap.add_argument("--label", default="")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", default=None, help="append the per-run rows to this file")
    args = ap.parse_args()
    l1 = {}
    if args.l1_k:
        l1["k"] = tuple(args.l1_k)
    if args.l1_gamma:
        l1["gamma"] = tuple(args.l1_gamma)
    if args.l1_adapt_w is not None:
        l1["adapt_w"] = bool(args.l1_adapt_w)
    dob = {"bandwidth": tuple(args.dob_bandwidth)} if args.dob_bandwidth else {}
    pid = {}
    if args.pid:
        g = args.pid
        pid = {"kp": (g[0], g[1]), "ki": (g[2], g[3]), "kd": (g[4], g[5])}
    jobs = [
        {
            "scenario": args.scenario, "duration": args.duration, "model": args.model,
            "theta_scale": args.theta_scale, "torque_max": args.torque_max, "l1": l1,
            "pid": pid, "dob": dob, "controller": c, "seed": s, "delay": d,
            "label": args.label,
        }
        for c in args.controllers for d in args.delays for s in range(args.seeds)
    ]  # fmt: skip
    rows = []
    with ProcessPoolExecutor(max(args.jobs, 1)) as pool:
        for i, row in enumerate(pool.map(run_one, jobs)):
            rows.append(row)
            print(f"  {i + 1}/{len(jobs)} {row}", file=sys.stderr, flush=True)
    if args.json:
        with open(args.json, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    print(
        f"{args.scenario}, {args.model} model, theta x{args.theta_scale:g}, {args.seeds} seeds, "
        f"wheel torque <= {args.torque_max:g} N m {args.label}"
    )
    print(f"{'ctrl':<5} {'delay':>5} {'rms_steady m':>18} {'max tilt deg':>16} "
          f"{'torque rms N m':>16} {'peak':>6} {'falls':>5}")  # fmt: skip
    for c in args.controllers:
        for d in args.delays:
            sel = [r for r in rows if r["controller"] == c and r["delay"] == d]
            ok = [r for r in sel if r["falls"] == 0]
            rms = interval([r["rms_steady"] for r in ok]) if ok else (math.nan, math.nan)
            tilt = interval([r["max_tilt_deg"] for r in sel])
            trms = interval([r["torque_rms"] for r in sel])
            peak = max(r["torque_peak"] for r in sel)
            falls = sum(r["falls"] for r in sel)
            print(
                f"{c:<5} {d:>5} {rms[0]:9.4f} +- {rms[1]:6.4f} {tilt[0]:8.2f} +- {tilt[1]:5.2f} "
                f"{trms[0]:8.3f} +- {trms[1]:5.3f} {peak:6.1f} {falls:5d}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
