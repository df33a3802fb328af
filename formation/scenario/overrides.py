"""Dotted-key overrides of a scenario's tables (``--set``, sweeps, ``load(path, overrides)``)."""

from __future__ import annotations

from typing import Any

from formation.scenario.sections import ScenarioError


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
