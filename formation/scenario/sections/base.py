"""What every section reader shares: the scenario's error class and its hard limits."""

from __future__ import annotations

from formation.config import ConfigError


class ScenarioError(ConfigError):
    """A scenario that cannot be run; the message names the file and the key."""


MAX_DURATION_S = 1e6  # about 11 days of simulated time: anything longer is a typo
MAX_SEED = 2**32 - 1
