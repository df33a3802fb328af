"""Scenario files (TOML): read per section, then built into the system a run needs.

``load(path, overrides)`` reads a file (or a name from ``scenarios/``), applies
dotted-key overrides to its tables (CLI flags and sweeps use them: the same
validation as a key written in the file), reads every section
(:mod:`formation.scenario.sections`), and builds the world's and every
agent's configuration (:mod:`formation.scenario.build`). Any problem raises
:class:`ScenarioError` with one line naming the file, the key and the problem::

    scenarios/x.toml: timing.control_period_s: must be > 0, got -1

``docs/scenario.md`` lists every key.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from formation.config import ConfigError
from formation.scenario.build import Scenario, build_with_overrides
from formation.scenario.overrides import set_dotted
from formation.scenario.sections import CONTROLLERS, Runtime, ScenarioError

__all__ = [
    "CONTROLLERS",
    "SCENARIO_DIR",
    "Runtime",
    "Scenario",
    "ScenarioError",
    "load",
    "parse",
    "resolve",
    "set_dotted",
]

SCENARIO_DIR = Path(__file__).resolve().parent.parent.parent / "scenarios"


def resolve(path: str | Path | None) -> Path:
    """A scenario path, or a name from scenarios/ ("paper" -> scenarios/paper.toml)."""
    if path is None:
        return SCENARIO_DIR / "paper.toml"
    p = Path(path)
    bare = not p.suffix and p.parent == Path(".")  # a name: scenarios/<name>.toml
    named = SCENARIO_DIR / f"{path}.toml"
    if p.is_dir():
        # A folder is never a scenario: a bare name that is also a folder here (a run's
        # --out folder named after its scenario, say) means the scenario.
        if bare and named.exists():
            return named
        raise ScenarioError(f"{path}: is a folder, not a scenario file")
    if p.exists():
        return p
    if bare:
        if named.exists():
            return named
        raise ScenarioError(f"{path}: no such scenario file (nor scenarios/{path}.toml)")
    raise ScenarioError(f"{path}: no such scenario file")


def read_toml(p: Path, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """A TOML file's tables, or one clear line saying why not."""
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise error(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not a text file (not UTF-8 at byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from None


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file, with ``overrides`` applied first.

    ``overrides`` maps dotted keys to values, e.g. ``{"controller.motion": "pid",
    "faults.sensor.loss": 0.1}``: each is set in the file's tables before
    validation, so a wrong key or value is reported like one written in the file.
    """
    p = resolve(path)
    return parse(read_toml(p, ScenarioError), str(p), overrides)


def parse(
    data: dict[str, Any], source: str = "<scenario>", overrides: dict[str, Any] | None = None
) -> Scenario:
    """Validate scenario tables (as ``tomllib`` returns them) and build the system."""
    return build_with_overrides(data, source, overrides or {})
