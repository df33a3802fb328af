"""Dotted-key overrides of a scenario's tables (``--set``, sweeps, ``load(path, overrides)``)."""

from __future__ import annotations

import math
import tomllib
from typing import Any

from formation.scenario.sections import ScenarioError


def parse_set(item: str) -> tuple[str, Any]:
    """``KEY=VALUE`` as ``--set`` takes it: VALUE is TOML, or a bare word as a string."""
    key, eq, text = item.partition("=")
    key, text = key.strip(), text.strip()
    if not eq or not key:
        raise ScenarioError(f"--set {item!r}: expected KEY=VALUE")
    flag = f"--set {key}"
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if text and all(ch.isalnum() or ch in "_-./" for ch in text):
            return key, text
        raise ScenarioError(f"{flag}: {text!r} is not a TOML value") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(f"{flag}: must be finite, got {text}")
    return key, v


def set_dotted(data: dict, key: str, value: Any, source: str = "<scenario>") -> None:
    """Set ``data["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way."""
    parts = key.split(".")
    if not all(parts):
        raise ScenarioError(f"{source}: override {key!r}: not a dotted key")
    table = data
    for i, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            where = ".".join(parts[: i + 1])
            raise ScenarioError(f"{source}: override {key!r}: {where} is not a table")
    table[parts[-1]] = value
