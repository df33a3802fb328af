"""The runs of an experiment: its points (a grid or a random sample) times its seeds.

Everything here is a pure function of the experiment file, so every machine computes the
same runs with the same ids and seeds, whichever worker runs them:

* a point's values come from the axes (the grid's product, or draw ``i`` of a random
  sample seeded by ``(experiment.seed, i)``, so a larger sample extends a smaller one);
* replicate ``k``'s seed is a sha256 of ``(experiment.seed, k)``: the same seeds at every
  point by default (common random numbers: two controllers or two loss levels face the
  same noise and the same fault draws, so their difference is not seed noise), or also of
  the point's values with ``common_seeds = false``;
* the seed is also the fault injector's (``faults.seed``) unless the experiment sets it;
* a run's id is a sha256 of its scenario overrides, seed and mode.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from formation.sweep.experiment import Axis, Experiment, ExperimentError, Value, stable_digest

SEED_SPACE = 2**31 - 1  # seeds fit numpy's SeedSequence and every int32 consumer


@dataclass(frozen=True)
class RunSpec:
    """One run: a point of the experiment and one of its seeds."""

    run_id: str
    point: int  # index of the point in the plan
    replicate: int  # index of the seed at this point
    seed: int
    params: dict[str, Value]  # axis name -> value (the table's parameter columns)
    overrides: dict[str, Value]  # scenario key -> value, for formation.scenario.load
    controller: str = ""  # filled in by validate()

    def label(self) -> str:
        values = " ".join(f"{k}={_short(v)}" for k, v in self.params.items())
        return f"{self.run_id} {values} seed={self.seed}".strip()


def _short(v: Value) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def stable_int(*parts: Any) -> int:
    """A seed in [0, 2^31 - 1) from ``parts``: sha256, not Python's salted hash()."""
    return int(stable_digest(list(parts))[:15], 16) % SEED_SPACE


def points(ex: Experiment) -> list[dict[str, Value]]:
    """The experiment's points: axis name -> value, in a stable order."""
    if not ex.axes:
        return [{}]
    if ex.sample == "grid":
        levels = [grid_levels(a) for a in ex.axes]
        return [dict(zip([a.name for a in ex.axes], combo)) for combo in itertools.product(*levels)]
    return [random_point(ex, i) for i in range(ex.points or 0)]


def grid_levels(axis: Axis) -> list[Value]:
    """An axis' levels in a grid: its values, or ``num`` points from low to high."""
    if axis.values is not None:
        return list(axis.values)
    if axis.num is None:  # the experiment reader refuses such a grid: a caller's mistake
        raise ValueError(f"axes.{axis.name}: a range in a grid needs a number of points")
    space = np.geomspace if axis.log else np.linspace
    levels = space(*axis.bounds, axis.num)
    if axis.integer:
        return sorted({int(round(v)) for v in levels})
    return [float(v) for v in levels]


def random_point(ex: Experiment, i: int) -> dict[str, Value]:
    """Draw ``i`` of the random sample: uniform over values, ranges (log-)uniform."""
    rng = np.random.default_rng([ex.seed, i, 0x5EE9])
    point: dict[str, Value] = {}
    for a in ex.axes:
        if a.values is not None:
            point[a.name] = a.values[int(rng.integers(len(a.values)))]
            continue
        low, high = a.bounds
        if a.integer:
            point[a.name] = int(rng.integers(int(low), int(high) + 1))
        elif a.log:
            point[a.name] = float(np.exp(rng.uniform(np.log(low), np.log(high))))
        else:
            point[a.name] = float(rng.uniform(low, high))
    return point


def overrides_of(ex: Experiment, point: dict[str, Value]) -> dict[str, Value]:
    """The scenario overrides of one point: [set], then each axis' keys filled in."""
    out = dict(ex.fixed)
    labels = {k: v for k, v in point.items()}
    for a in ex.axes:
        for template in a.keys:
            try:
                key = template.format(**labels)
            except (KeyError, IndexError, ValueError) as exc:
                raise ex.fail(f"axes.{a.name}.keys", f"cannot fill {template!r}: {exc}") from None
            out[key] = point[a.name]
    return out


def plan(ex: Experiment) -> list[RunSpec]:
    """Every run of the experiment, replicate-major (all points of seed 0 first, ...).

    Replicate-major so an interrupted or half-done sweep already covers the whole space.
    """
    pts = points(ex)
    specs = []
    for k in range(ex.seeds):
        for i, point in enumerate(pts):
            seed = stable_int(ex.seed, k) if ex.common_seeds else stable_int(ex.seed, k, point)
            overrides = overrides_of(ex, point)
            overrides.setdefault("faults.seed", seed)
            run_id = "r" + stable_digest([overrides, seed, ex.mode])[:12]
            specs.append(RunSpec(run_id, i, k, seed, dict(point), overrides))
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):  # two points with the same overrides: a useless axis
        raise ExperimentError(
            f"{ex.path}: axes: two points run the same scenario (an axis sets nothing that differs)"
        )
    return specs


def validate(ex: Experiment, specs: list[RunSpec]) -> list[RunSpec]:
    """Build every point's scenario once, here, before any cluster starts.

    A bad axis value is then one line naming the experiment file, the axis and the
    scenario's own message; returns the specs with their controller filled in.
    """
    from dataclasses import replace

    from formation.scenario import ScenarioError, load

    controllers: dict[int, str] = {}
    for spec in specs:
        if spec.point in controllers:
            continue
        try:
            controllers[spec.point] = load(ex.scenario, spec.overrides).controller
        except ScenarioError as exc:
            where = ", ".join(f"{k} = {json.dumps(v)}" for k, v in spec.params.items())
            raise ExperimentError(f"{ex.path}: point {where or '(base)'}: {exc}") from None
    return [replace(s, controller=controllers[s.point]) for s in specs]
