"""What every section reader shares: the scenario's error class and its hard limits."""

from __future__ import annotations

from collections.abc import Iterable

from formation.config import ConfigError, Table


class ScenarioError(ConfigError):
    """A scenario that cannot be run; the message names the file and the key."""


MAX_DURATION_S = 1e6  # about 11 days of simulated time: anything longer is a typo
MAX_SEED = 2**32 - 1


def known_keys(t: Table, keys: Iterable[str]) -> Table:
    """Refuse any key of ``t`` outside ``keys`` before a value is read: a misspelt required
    key (``centre`` for ``center``) is then reported as the unknown key it is, not as the
    key it was meant to be, missing. The reader's own ``done()`` still runs at its end."""
    t.used.update(keys)
    t.done()
    return t
