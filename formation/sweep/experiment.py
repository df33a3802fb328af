"""Experiment files (TOML): a base scenario, axes over scenario keys, seeds, what to keep.

Validated like scenario files: an unknown key, a wrong type or an impossible value raises
:class:`ExperimentError` naming the file, the key and the problem in one line, e.g.
``experiments/x.toml: experiment.seeds: must be >= 1, got 0``. ``docs/sweeps.md`` lists
every key. A minimal file::

    [experiment]
    scenario = "paper"        # a path (relative to this file) or a name in scenarios/
    seeds = 5

    [set]                     # fixed overrides of every run (a scenario key, not scenario.seed)
    scenario.duration_s = 30.0

    [axes]                    # one axis per scenario key; the runs are their product
    controller.motion = ["l1", "pid"]
    faults.loss = [0.0, 0.1, 0.3]

An axis is a list of values, a range ``{ low = 0, high = 100, num = 5, log = false }``
(linspace in a grid, uniform in a random sample) or a named table with ``values`` (or a
range) and ``keys``: scenario keys that may name other axes in braces, so one axis can
drive several keys and a label axis can pick which key another axis sets::

    [axes.channel]            # a label: sets no key itself
    values = ["sensor", "command", "share"]
    [axes.loss]
    values = [0.0, 0.1, 0.3]
    keys = ["faults.{channel}.loss"]
"""

from __future__ import annotations

import fnmatch
import hashlib
import itertools
import json
import string
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation.config import ConfigError
from formation.placement import IN_PROCESS_UNUSED
from formation.same_scenario import stable_digest
from formation.scenario import read_toml
from formation.sweep.metrics import DEFAULT_PLOTS, KNOWN_METRICS

MODES = ("inprocess", "processes")
SAMPLES = ("grid", "random")
_EXPERIMENT_KEYS = {
    "name",
    "description",
    "scenario",
    "mode",
    "seeds",
    "seed",
    "common_seeds",
    "sample",
    "points",
    "metrics",
    "plots",
    "baseline",
}
_AXIS_KEYS = {"values", "low", "high", "num", "log", "keys"}
_RANGE_KEYS = {"low", "high", "num", "log"}


class ExperimentError(ConfigError):
    """An experiment that cannot be run; the message names the file and the key."""


Value = bool | int | float | str | list


@dataclass(frozen=True)
class Axis:
    """One swept dimension: its name (the table column), its levels, the keys it sets.

    ``values`` is a list of levels, or None for a range (``low``..``high``), which a grid
    cuts into ``num`` points and a random sample draws from (log-uniform if ``log``).
    ``keys`` are scenario keys, possibly with ``{axis}`` placeholders; an empty tuple
    makes a label axis that only fills other axes' placeholders.
    """

    name: str
    keys: tuple[str, ...]
    values: tuple[Value, ...] | None = None
    low: int | float | None = None  # ints stay ints: an integer range draws integers
    high: int | float | None = None
    num: int | None = None
    log: bool = False

    @property
    def bounds(self) -> tuple[float, float]:
        """``(low, high)`` of a range axis; a ValueError on an axis of values."""
        if self.low is None or self.high is None:
            raise ValueError(f"axes.{self.name} is a list of values, not a range")
        return self.low, self.high

    @property
    def integer(self) -> bool:
        """A range of integers: both ends are written as integers."""
        return isinstance(self.low, int) and isinstance(self.high, int)

    def spec(self) -> dict[str, Any]:
        """The axis as plain data (fingerprints, the table's metadata)."""
        return {
            "name": self.name,
            "keys": list(self.keys),
            "values": None if self.values is None else list(self.values),
            "low": self.low,
            "high": self.high,
            "num": self.num,
            "log": self.log,
        }


@dataclass(frozen=True)
class Experiment:
    """A validated experiment file."""

    path: Path
    name: str
    scenario: Path
    scenario_text: str
    description: str = ""
    mode: str = "inprocess"
    seeds: int = 1
    seed: int = 0  # salt of the seed derivation
    common_seeds: bool = True
    sample: str = "grid"
    points: int | None = None  # random sample size
    fixed: dict[str, Value] = field(default_factory=dict)
    axes: tuple[Axis, ...] = ()
    metrics: tuple[str, ...] = ("*",)
    plots: tuple[str, ...] = DEFAULT_PLOTS
    baseline: dict[str, Value] = field(default_factory=dict)
    flags: tuple[str, ...] = ()  # the command-line flags that changed it (--seeds, --duration)

    @property
    def source(self) -> str:
        return str(self.path)

    def fail(self, key: str, problem: str) -> ExperimentError:
        return ExperimentError(f"{self.path}: {key}: {problem}")

    def fingerprint_parts(self) -> dict[str, Any]:
        """What a results folder must agree on to be resumed (not the seed count)."""
        return {
            "scenario text": hashlib.sha256(self.scenario_text.encode()).hexdigest(),
            "mode": self.mode,
            "[set]": self.fixed,
            "axes": [a.spec() for a in self.axes],
            "sample": self.sample,
            "seed": self.seed,
            "common_seeds": self.common_seeds,
            "metrics": list(self.metrics),
        }

    def fingerprint(self) -> str:
        return stable_digest(self.fingerprint_parts())


# -- reading ------------------------------------------------------------------------------
def load_experiment(
    path: str | Path, seeds: int | None = None, duration: float | None = None
) -> Experiment:
    """Read and validate an experiment file; ``seeds``/``duration`` override it (CLI flags)."""
    p = Path(path)
    if not p.is_file():
        raise ExperimentError(f"{p}: no such experiment file")
    return parse_experiment(read_toml(p, ExperimentError), p, seeds=seeds, duration=duration)


def parse_experiment(
    data: dict, path: Path, seeds: int | None = None, duration: float | None = None
) -> Experiment:
    def fail(key: str, problem: str) -> ExperimentError:
        return ExperimentError(f"{path}: {key}: {problem}")

    extra = sorted(set(data) - {"experiment", "set", "axes"})
    if extra:
        raise fail(extra[0], "unknown table (known: experiment, set, axes)")
    ex = _table(data, "experiment", fail)
    unknown = sorted(set(ex) - _EXPERIMENT_KEYS)
    if unknown:
        raise fail(
            f"experiment.{unknown[0]}",
            f"unknown key (known: {', '.join(sorted(_EXPERIMENT_KEYS))})",
        )

    def get(key: str, kind: type | tuple, default: Any, check=None) -> Any:
        if key not in ex:
            return default
        value = ex[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(value, bool) and bool not in kinds:
            raise fail(f"experiment.{key}", f"expected {_names(kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise fail(f"experiment.{key}", f"expected {_names(kinds)}, got {value!r}")
        if check is not None and (problem := check(value)):
            raise fail(f"experiment.{key}", f"{problem}, got {value!r}")
        return value

    name = get("name", str, path.stem, lambda v: None if v.strip() else "must not be empty")
    scenario_ref = get("scenario", str, "paper")
    scenario = _resolve_scenario(scenario_ref, path, fail)
    mode = get("mode", str, "inprocess", lambda v: None if v in MODES else _one_of(MODES))
    n_seeds = get("seeds", int, 1, lambda v: None if v >= 1 else "must be >= 1")
    if seeds is not None:
        if seeds < 1:
            raise ExperimentError(f"--seeds: must be >= 1, got {seeds}")
        n_seeds = seeds
    sample = get("sample", str, "grid", lambda v: None if v in SAMPLES else _one_of(SAMPLES))
    points = get("points", int, None, lambda v: None if v >= 1 else "must be >= 1")
    metrics = _patterns(get("metrics", list, ["*"]), "experiment.metrics", fail)
    plots = _patterns(get("plots", list, list(DEFAULT_PLOTS)), "experiment.plots", fail)

    fixed = _fixed(data, duration, fail)
    axes = _axes(_table(data, "axes", fail), fail)
    _check_keys(axes, fixed, path, duration is not None)
    _check_run_keys(axes, fixed, mode, fail)
    _check_sample(sample, points, axes, fail)
    baseline = get("baseline", dict, {})
    _check_baseline(baseline, axes, fail)
    return Experiment(
        path=path,
        name=name,
        scenario=scenario,
        scenario_text=scenario.read_text(),
        description=get("description", str, ""),
        mode=mode,
        seeds=n_seeds,
        seed=get("seed", int, 0, lambda v: None if v >= 0 else "must be >= 0"),
        common_seeds=get("common_seeds", bool, True),
        sample=sample,
        points=points,
        fixed=fixed,
        axes=tuple(axes),
        metrics=metrics,
        plots=plots,
        baseline=dict(baseline),
        flags=(
            *(("--seeds", str(seeds)) if seeds is not None else ()),
            *(("--duration", repr(float(duration))) if duration is not None else ()),
        ),  # fmt: skip
    )


def _fixed(data: dict, duration: float | None, fail) -> dict[str, Any]:
    """The [set] table as dotted keys; ``duration`` (the --duration flag) overrides it."""
    fixed = _flatten(_table(data, "set", fail), "set", fail, leaf=lambda v: not isinstance(v, dict))
    if duration is not None:
        if not duration > 0:
            raise ExperimentError(f"--duration: must be > 0, got {duration}")
        fixed["scenario.duration_s"] = float(duration)
    return fixed


def _check_sample(sample: str, points: int | None, axes: list[Axis], fail) -> None:
    if sample == "random" and points is None:
        raise fail("experiment.points", "missing: a random sample needs a number of points")
    if sample == "grid" and points is not None:
        raise fail("experiment.points", 'only for sample = "random"')
    if sample == "random" and not axes:
        raise fail("axes", "a random sample needs at least one axis")
    for a in axes:
        if a.values is None and sample == "grid" and a.num is None:
            raise fail(f"axes.{a.name}.num", "missing: a range in a grid needs a number of points")


def _check_baseline(baseline: dict, axes: list[Axis], fail) -> None:
    """Each baseline key is an axis and its value one of that axis' values."""
    names = {a.name: a for a in axes}
    for key, value in baseline.items():
        if key not in names:
            raise fail(f"experiment.baseline.{key}", f"not an axis (axes: {', '.join(names)})")
        levels = names[key].values
        if levels is None or value not in levels:
            raise fail(f"experiment.baseline.{key}", f"not one of the axis' values, got {value!r}")


def _table(data: dict, key: str, fail) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise fail(key, f"must be a table, got {type(value).__name__}")
    return value


def _names(kinds: tuple) -> str:
    names = {int: "an integer", float: "a number", str: "a string", bool: "a boolean"}
    names.update({list: "a list", dict: "a table"})
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _one_of(options) -> str:
    return f"must be one of {', '.join(options)}"


def _resolve_scenario(ref: str, experiment: Path, fail) -> Path:
    """The base scenario: a path relative to the experiment file, or a scenarios/ name."""
    from formation.scenario import ScenarioError, resolve

    candidate = (experiment.parent / ref).resolve()
    if candidate.is_file():
        return candidate
    try:
        return resolve(ref).resolve()
    except ScenarioError:
        raise fail(
            "experiment.scenario", f"no such scenario file (nor scenarios/{ref}.toml), got {ref!r}"
        ) from None


def _patterns(value: list, key: str, fail) -> tuple[str, ...]:
    """Metric names or fnmatch patterns; each must match a known metric."""
    out = []
    for p in value:
        if not isinstance(p, str):
            raise fail(key, f"expected metric names, got {p!r}")
        if not fnmatch.filter(KNOWN_METRICS, p):
            raise fail(key, f"{p!r} matches no metric (known: {', '.join(KNOWN_METRICS)})")
        out.append(p)
    return tuple(out)


def _flatten(table: dict, where: str, fail, leaf) -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``, stopping at values for which ``leaf`` holds."""
    out: dict[str, Any] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else k
            if leaf(v):
                out[key] = v
            elif isinstance(v, dict):
                walk(v, key)
            else:
                raise fail(f"{where}.{key}", f"expected a list of values or a table, got {v!r}")

    walk(table, "")
    return out


def _is_axis_spec(v: Any) -> bool:
    return isinstance(v, list) or (isinstance(v, dict) and bool(set(v) & _AXIS_KEYS))


def _axes(table: dict, fail) -> list[Axis]:
    flat = _flatten(table, "axes", fail, leaf=_is_axis_spec)
    axes = [_axis(name, spec, fail) for name, spec in flat.items()]
    names = {a.name for a in axes}
    referenced = set()
    for a in axes:
        for key in a.keys:
            for ref in _placeholders(key, f"axes.{a.name}.keys", fail):
                if ref not in names:
                    raise fail(
                        f"axes.{a.name}.keys",
                        f"{{{ref}}} names no axis (axes: {', '.join(sorted(names))})",
                    )
                if ref == a.name:
                    raise fail(f"axes.{a.name}.keys", f"{{{ref}}} names the axis itself")
                referenced.add(ref)
    # An axis without keys sets the scenario key of its own name, unless others use it as a label.
    out = []
    for a in axes:
        if not a.keys and a.name not in referenced:
            a = Axis(a.name, (a.name,), a.values, a.low, a.high, a.num, a.log)
        out.append(a)
    return out


def _placeholders(template: str, where: str, fail) -> list[str]:
    try:
        return [f for _, f, _, _ in string.Formatter().parse(template) if f is not None]
    except ValueError as exc:
        raise fail(where, f"bad key template {template!r}: {exc}") from None


def _axis(name: str, spec: Any, fail) -> Axis:
    at = f"axes.{name}"
    if isinstance(spec, list):
        spec = {"values": spec}
    unknown = sorted(set(spec) - _AXIS_KEYS)
    if unknown:
        raise fail(f"{at}.{unknown[0]}", f"unknown key (known: {', '.join(sorted(_AXIS_KEYS))})")
    keys = spec.get("keys", [])
    if isinstance(keys, str):
        keys = [keys]
    if not isinstance(keys, list) or not all(isinstance(k, str) and k for k in keys):
        raise fail(f"{at}.keys", f"expected a list of scenario keys, got {keys!r}")
    if "values" in spec:
        if set(spec) & _RANGE_KEYS:
            raise fail(at, "give values or a range (low, high, num), not both")
        return Axis(name, tuple(keys), values=_axis_values(spec["values"], at, fail))
    if "low" not in spec and "high" not in spec:
        raise fail(at, "needs values = [...] or a range (low, high)")
    return _axis_range(name, tuple(keys), spec, fail)


def _axis_values(values: Any, at: str, fail) -> tuple:
    if not isinstance(values, list) or not values:
        raise fail(f"{at}.values", f"expected a non-empty list, got {values!r}")
    if any(isinstance(v, dict) for v in values):
        raise fail(f"{at}.values", "values must be plain values, not tables")
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise fail(f"{at}.values", f"repeated value in {values!r}")
    return tuple(values)


def _axis_range(name: str, keys: tuple[str, ...], spec: Any, fail) -> Axis:
    at = f"axes.{name}"
    low, high = spec.get("low"), spec.get("high")
    for k, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise fail(f"{at}.{k}", f"expected a number, got {v!r}")
    if not low < high:
        raise fail(f"{at}.high", f"must be > low ({low}), got {high}")
    num = spec.get("num")
    if num is not None and (isinstance(num, bool) or not isinstance(num, int) or num < 2):
        raise fail(f"{at}.num", f"expected an integer >= 2, got {num!r}")
    log = spec.get("log", False)
    if not isinstance(log, bool):
        raise fail(f"{at}.log", f"expected a boolean, got {log!r}")
    if log and low <= 0:
        raise fail(f"{at}.low", f"must be > 0 on a log range, got {low}")
    return Axis(name, keys, low=low, high=high, num=num, log=log)


def _check_keys(axes: list[Axis], fixed: dict, path: Path, duration_flag: bool) -> None:
    """No scenario key set twice (by two axes, or by an axis and [set] or --duration)."""
    owner: dict[str, str] = {}
    for a in axes:
        for key in a.keys:
            if key in fixed:
                if duration_flag and key == "scenario.duration_s":
                    raise ExperimentError(f"--duration: {path}: axes.{a.name} sweeps {key}")
                raise ExperimentError(f"{path}: axes.{a.name}: {key} is also in [set]")
            if key in owner:
                raise ExperimentError(
                    f"{path}: axes.{a.name}: {key} is also set by axes.{owner[key]}"
                )
            owner[key] = a.name


def _check_run_keys(axes: list[Axis], fixed: dict, mode: str, fail) -> None:
    """Refuse a key [set] or an axis sets that the runs would not honour: its points would be
    the same run under other names (the same digest, a flat curve that says nothing)."""
    for where, key, values in _keys_set(axes, fixed):
        problem = _not_honoured(key, values, mode)
        if problem:
            raise fail(where, f"{key} {problem}")


def _keys_set(axes: list[Axis], fixed: dict) -> list[tuple[str, str, list]]:
    """``(where, scenario key, its values)`` for each key of [set] and of each axis."""
    out: list[tuple[str, str, list]] = [(f"set.{k}", k, [v]) for k, v in fixed.items()]
    names = {a.name: a for a in axes}
    for a in axes:
        levels = list(a.values) if a.values is not None else list(a.bounds)
        where = f"axes.{a.name}" if a.keys == (a.name,) else f"axes.{a.name}.keys"
        out += [(where, key, levels) for t in a.keys for key in _filled(t, names)]
    return out


def _not_honoured(key: str, values: list, mode: str) -> str | None:
    """Why the runs would ignore ``key`` set to ``values``, or None. ``scenario.seed``: each
    run's seed is the sweep's, which formation.api.run takes over the file's."""
    if _within(key, "scenario.seed"):
        return ("is each run's seed, which the sweep derives: use experiment.seeds (runs per "
                "point) and experiment.seed (their salt) instead")  # fmt: skip
    table = key.split(".")[0]
    if mode != "inprocess" or table not in IN_PROCESS_UNUSED:
        return None
    if key == "runtime.clock" and all(v == "lockstep" for v in values):
        return None
    return f'is not used in process ({IN_PROCESS_UNUSED[table]}); use experiment.mode = "processes"'


def _filled(template: str, axes: dict[str, Axis]) -> list[str]:
    """Every key ``template`` can become, its ``{axis}`` placeholders filled with each value
    of those axes (a range's low end stands for all of it: a number names no table)."""
    refs = [f for _, f, _, _ in string.Formatter().parse(template) if f]
    levels = [axes[r].values or (axes[r].low,) for r in refs]
    out = []
    for combo in itertools.product(*levels):
        try:
            out.append(template.format(**dict(zip(refs, combo))))
        except (KeyError, IndexError, ValueError, AttributeError):
            pass  # a template no value fills: the plan says so (formation.sweep.plan.overrides_of)
    return out


def _within(key: str, other: str) -> bool:
    """Whether setting ``key`` sets ``other`` or a value inside it."""
    return key == other or key.startswith(other + ".")
