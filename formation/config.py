"""One small reader for every configuration file: scenarios, their faults and bus tables, experiments.

A :class:`Table` wraps one TOML table, remembers which keys were read, and
turns every problem into a :class:`ConfigError` whose one-line message names
the file, the dotted key and the problem::

    scenarios/x.toml: timing.control_period_s: must be > 0, got -1

Numbers must be finite everywhere (TOML allows ``inf`` and ``nan``; a
duration of ``inf`` or a delay of ``nan`` is never what a user meant).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal, overload

Check = Callable[[Any], str | None]


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the file and the key."""


_KIND_NAMES = {
    int: "an integer",
    float: "a number",
    str: "a string",
    bool: "a boolean",
    list: "a list",
    dict: "a table",
}


def _names(kinds: tuple[type, ...]) -> str:
    return " or ".join(_KIND_NAMES.get(k, k.__name__) for k in kinds)


class Table:
    """One TOML table whose keys are read through typed getters; leftovers are errors."""

    def __init__(self, data: Any, where: str, source: str, error: type[ConfigError] = ConfigError):
        self.error = error
        self.where, self.source = where, source
        if not isinstance(data, dict):
            raise self.fail_here(f"must be a table, got {type(data).__name__} {data!r}")
        self.data = data
        self.used: set[str] = set()

    # -- errors -------------------------------------------------------------------
    def key(self, key: str) -> str:
        """The dotted name of ``key`` in this table."""
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, problem: str) -> ConfigError:
        return self.error(f"{self.source}: {self.key(key)}: {problem}")

    def fail_here(self, problem: str) -> ConfigError:
        return self.error(f"{self.source}: {self.where or '(top level)'}: {problem}")

    # -- getters ------------------------------------------------------------------
    def has(self, key: str) -> bool:
        return key in self.data

    def get(
        self,
        key: str,
        kind: type | tuple[type, ...],
        default: Any = None,
        check: Check | None = None,
        required: bool = False,
    ) -> Any:
        """``data[key]`` checked against ``kind`` (ints accepted as floats) and ``check``."""
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self.fail(key, "missing")
            return default
        return self.value(key, self.data[key], kind, check)

    def value(
        self, key: str, value: Any, kind: type | tuple[type, ...], check: Check | None
    ) -> Any:
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(value, bool) and bool not in kinds:
            raise self.fail(key, f"expected {_names(kinds)}, got a boolean")
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kinds):
            raise self.fail(key, f"expected {_names(kinds)}, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.fail(key, f"must be finite, got {value!r}")
        if check is not None:
            problem = check(value)
            if problem:
                raise self.fail(key, f"{problem}, got {value!r}")
        return value

    def number(self, key: str, default: float | None = None, check: Check | None = None,
               required: bool = False) -> float:  # fmt: skip
        return self.get(key, float, default, check, required)

    @overload
    def numbers(self, key: str, length: int | None, default: Sequence[float],
                check: Check | None = None, required: bool = False) -> tuple[float, ...]: ...  # fmt: skip
    @overload
    def numbers(self, key: str, length: int | None, default: None = None,
                check: Check | None = None, *, required: Literal[True]) -> tuple[float, ...]: ...  # fmt: skip
    @overload
    def numbers(self, key: str, length: int | None, default: None = None,
                check: Check | None = None, required: bool = False) -> tuple[float, ...] | None: ...  # fmt: skip

    def numbers(
        self,
        key: str,
        length: int | None,
        default: Sequence[float] | None = None,
        check: Check | None = None,
        required: bool = False,
    ) -> tuple[float, ...] | None:
        """A list of finite numbers (of fixed ``length`` if given), as a tuple.

        None only when the key is absent, not required and without a default.
        """
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self.fail(key, "missing")
            return None if default is None else tuple(float(v) for v in default)
        value = self.data[key]
        if not isinstance(value, list):
            raise self.fail(key, f"expected a list of numbers, got {value!r}")
        if length is not None and len(value) != length:
            raise self.fail(key, f"expected {length} numbers, got {len(value)}")
        return tuple(self.value(key, v, float, check) for v in value)

    @overload
    def pair(self, key: str, default: tuple[float, float], check: Check | None = None,
             required: bool = False) -> tuple[float, float]: ...  # fmt: skip
    @overload
    def pair(self, key: str, default: None = None, check: Check | None = None, *,
             required: Literal[True]) -> tuple[float, float]: ...  # fmt: skip
    @overload
    def pair(self, key: str, default: None = None, check: Check | None = None,
             required: bool = False) -> tuple[float, float] | None: ...  # fmt: skip

    def pair(
        self,
        key: str,
        default: tuple[float, float] | None = None,
        check: Check | None = None,
        required: bool = False,
    ) -> tuple[float, float] | None:
        """Two finite numbers (a point, a per-channel pair), typed as a pair."""
        v = self.numbers(key, 2, default, check, required=required)
        return None if v is None else (v[0], v[1])

    def table(self, key: str) -> Table:
        """The sub-table ``key`` (empty if absent)."""
        self.used.add(key)
        return Table(self.data.get(key, {}), self.key(key), self.source, self.error)

    def tables(self, key: str) -> list[Table]:
        """The array of tables ``[[key]]`` (empty if absent)."""
        self.used.add(key)
        value = self.data.get(key, [])
        if not isinstance(value, list):
            raise self.fail(key, "expected an array of tables ([[...]])")
        return [
            Table(v, f"{self.key(key)}[{i}]", self.source, self.error) for i, v in enumerate(value)
        ]

    def done(self) -> None:
        """Refuse keys nobody read: a key that does nothing is an error."""
        extra = sorted(set(self.data) - self.used)
        if extra:
            known = ", ".join(sorted(self.used)) or "none"
            raise self.fail(extra[0], f"unknown key (known: {known})")


# -- checks ------------------------------------------------------------------------------
def positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v: float) -> str | None:
    return None if v >= 0 else "must be >= 0"


def probability(v: float) -> str | None:
    return None if 0 <= v <= 1 else "must be in [0, 1]"


def at_most(limit: float) -> Check:
    return lambda v: None if v <= limit else f"must be <= {limit:g}"


def in_range(lo: float, hi: float) -> Check:
    return lambda v: None if lo <= v <= hi else f"must be in [{lo:g}, {hi:g}]"


def one_of(options: Sequence[Any]) -> Check:
    return lambda v: None if v in options else f"must be one of {', '.join(map(str, options))}"


def all_of(*checks: Check) -> Check:
    def check(v: Any) -> str | None:
        for c in checks:
            problem = c(v)
            if problem:
                return problem
        return None

    return check
