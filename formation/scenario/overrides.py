"""Dotted-key overrides of a scenario's tables (``--set``, sweeps, ``load(path, overrides)``).

A table value merges into the table already there: ``faults.share = {delay_ms = 60}`` sets
``faults.share.delay_ms`` and keeps the table's other keys (from the file, a flag or an
earlier override), exactly as ``faults.share.delay_ms = 60`` would. An override never removes
a key, so an empty table (which would set nothing) is refused. Arrays are values: an array
(of tables too) replaces what is there.
"""

from __future__ import annotations

import copy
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
    if '"' in key or "'" in key:
        key = _unquoted(key, flag)
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if text and all(ch.isalnum() or ch in "_-./" for ch in text):
            return key, text
        raise ScenarioError(f"{flag}: {text!r} is not a TOML value") from None
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(f"{flag}: must be finite, got {text}")
    return key, v


def _unquoted(key: str, flag: str) -> str:
    """A TOML dotted key with quoted parts (``scenario."duration_s"``) as the plain dotted
    key; a part with a dot in it cannot be one."""
    try:
        table = tomllib.loads(f"{key} = 0")
    except tomllib.TOMLDecodeError:
        raise ScenarioError(f"{flag}: not a TOML key") from None
    parts = []
    while isinstance(table, dict) and len(table) == 1:
        ((part, table),) = table.items()
        parts.append(part)
    if any("." in part or not part for part in parts):
        raise ScenarioError(f"{flag}: a key part with a dot in it, or empty, names no key")
    return ".".join(parts)


def flatten(key: str, value: Any) -> list[tuple[str, Any]]:
    """The dotted keys a ``--set key=value`` sets, in order (an inline table as its keys):
    what :func:`set_dotted` does with it, one key at a time, so that a caller can see which
    keys two overrides share."""
    _not_empty(key, value, f"--set {key}")
    return _leaves(key, value)


def _leaves(key: str, value: Any) -> list[tuple[str, Any]]:
    if not isinstance(value, dict):
        return [(key, value)]
    return [kv for k, v in value.items() for kv in _leaves(f"{key}.{k}", v)]


def _not_empty(key: str, value: Any, where: str) -> None:
    """Refuse an empty table anywhere in ``value``: it would set nothing."""
    if not isinstance(value, dict):
        return
    if not value:
        raise ScenarioError(f"{where}: {key} is an empty table, which sets nothing (a table "
                            "merges into the scenario's; an override removes no key)")  # fmt: skip
    for k, v in value.items():
        _not_empty(f"{key}.{k}", v, where)


def set_dotted(data: dict, key: str, value: Any, source: str = "<scenario>") -> None:
    """Set ``data["a"]["b"] = value`` for ``key = "a.b"``, creating tables on the way; a
    table ``value`` merges into the table there (see the module's docstring)."""
    parts = key.split(".")
    if not all(parts):
        raise ScenarioError(f"{source}: override {key!r}: not a dotted key")
    _not_empty(key, value, f"{source}: override {key!r}")
    table = data
    for i, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            where = ".".join(parts[: i + 1])
            raise ScenarioError(f"{source}: override {key!r}: {where} is not a table")
    _put(table, parts[-1], value, key, source)


def _put(table: dict, name: str, value: Any, key: str, source: str) -> None:
    """``table[name] = value``, a table merged key by key into the one there."""
    if not isinstance(value, dict) or name not in table:
        table[name] = copy.deepcopy(value)  # never shared: a later override merges into it
        return
    old = table[name]
    if not isinstance(old, dict):
        raise ScenarioError(f"{source}: override {key!r}: {key} is not a table")
    for k, v in value.items():
        _put(old, k, v, f"{key}.{k}", source)
