"""Where ``formation run`` puts its processes, and whether the run is secure.

From the launcher's flags (``--router``, ``--secure``, ``--credentials``), the environment
(``FORMATION_ZENOH_MODE``, ``_LISTEN``, ``_CONNECT``, ``_SECURE``, ``_CREDENTIALS`` with
``_ROLE``) and the scenario's ``[bus]``, the launcher's own place in the run deciding every
child's (a child is placed by the flags the launcher gives it):

* **placement**: a flag wins over the environment, which wins over ``[bus]``, as for the
  tuning variables. ``MODE=client`` with ``CONNECT`` (one router) is ``--router``; ``LISTEN``
  (one endpoint) is the hub the launcher listens on, and so are ``[bus] mode = "client"``
  with ``connect`` and ``[bus] listen``; what ``formation run`` cannot do (router mode,
  ``CONNECT``/``[bus] connect`` in peer mode, where the launcher is the hub the others
  connect to, an empty ``LISTEN``/``listen``, several endpoints) is refused in one line
  naming the variable or the ``[bus]`` key. (A plant or agent started by hand without
  ``--connect``/``--listen``/``--router`` still takes ``[bus]``/the environment as they are.)
* **secure mode**: asked for by any of ``--secure``, ``--credentials``, ``[bus] secure =
  true``, ``FORMATION_ZENOH_SECURE=1`` or ``FORMATION_ZENOH_CREDENTIALS``. ``SECURE=0``
  with any other of them is a conflict and refused, never a silent downgrade nor a silent
  upgrade. ``FORMATION_ZENOH_CREDENTIALS`` is the run's credentials folder, as
  ``--credentials``; ``FORMATION_ZENOH_ROLE`` must then be ``launcher`` (the role of
  ``formation run``'s own process), and a ``--credentials`` naming another folder is refused.

:func:`run_place` makes and starts nothing: ``formation run`` calls it before it creates its
run folder. :func:`refuse_for_sweeps` is what the runs of a sweep cannot share.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from bus import keys
from bus.security import RunCredentials
from bus.session import ENV_PREFIX, BusConfig, BusConfigError, env_values
from bus.sources import name_sources
from bus.topology import CREDENTIALS_VAR, ROLE_VAR, SECURE_VAR, security_of

PLACEMENT = ("mode", "listen", "connect")  # the fields that place a process, of [bus] or env

# What the launcher's children do not inherit: it places them by flags (--connect/--router,
# --credentials). They do inherit the tuning variables, which apply to every process of a run.
PLACED_BY_FLAGS = (
    *(ENV_PREFIX + name.upper() for name in PLACEMENT),
    SECURE_VAR,
    CREDENTIALS_VAR,
    ROLE_VAR,
)


@dataclass(frozen=True)
class RunPlace:
    """The launcher's decision: its topology and its security."""

    router: str | None  # client mode through this router; None: peer mode, the launcher the hub
    hub: str | None  # peer mode: the endpoint the launcher listens on (None: a fresh port)
    secure: bool
    credentials: str | None  # an existing credentials folder (None: made for the run if secure)
    asked_by: tuple[str, ...] = ()  # what asked for secure mode, e.g. "FORMATION_ZENOH_SECURE=1"
    credentials_run: str | None = None  # the run the given credentials are for


def run_place(base: BusConfig | None, *, router: str | None = None, secure: bool = False,
              credentials: str | os.PathLike[str] | None = None, run_id: str | None = None,
              env: Mapping[str, str] | None = None) -> RunPlace:  # fmt: skip
    """The run's place from the flags (``router``, ``secure``, ``credentials``, ``run_id``),
    the environment (``os.environ`` if None) and ``base`` (the scenario's ``[bus]``, or None);
    :class:`~bus.session.BusConfigError` (credentials for another run than ``run_id``:
    :class:`~bus.security.CredentialsError`) naming the variable, flag or key for what cannot
    be. Nothing is made or started: ``formation run`` decides before its run folder."""
    env = os.environ if env is None else env
    flags = ("--secure",) if secure else ()
    asked_by, folder = security_of(base, keys.LAUNCHER, flags, credentials, env)
    credentials_run = None
    if folder is not None:  # loaded and checked now (their files; the run they are for)
        mine = RunCredentials.load(folder).for_role(keys.LAUNCHER)
        if run_id is not None:
            mine.require_run(run_id)
        credentials_run = mine.run_id
    # the tuning variables too, for every process of the run (tuning_of): checked here, first
    base = (base if base is not None else BusConfig()).with_env_tuning(env)
    from_env = env_values(env, PLACEMENT)  # parsed, errors naming the variable
    labels = {name: f"[bus] {name}" for name in PLACEMENT if getattr(base, name) !=
              getattr(BusConfig, name, None)}  # fmt: skip
    labels.update({name: ENV_PREFIX + name.upper() for name in from_env})
    if from_env.get("mode", base.mode) == "router":
        where = f"{ENV_PREFIX}MODE=router" if "mode" in from_env else '[bus] mode = "router"'
        raise BusConfigError(f"{where} is for `formation router`; a run is peer (the launcher "
                             "is the hub) or client of a router")  # fmt: skip
    if asked_by:
        labels["secure"] = asked_by[0]
    if router:  # the flag wins over the environment and [bus]
        from_env = {"mode": "client", "connect": (router,), "listen": None}
        labels.update(mode="--router", connect="--router")
    try:  # the environment over [bus], secure as decided: checked together (tls/ if secure)
        merged = replace(base, **from_env, secure=bool(asked_by))
    except BusConfigError as exc:
        raise BusConfigError(name_sources(str(exc), labels)) from None
    run_router, hub = _placement(merged, labels)
    if asked_by and run_router and folder is None and run_id is None:
        raise BusConfigError("a secure run through a router needs --credentials or "
                             f"{CREDENTIALS_VAR} (the router holds them before the run "
                             "starts)")  # fmt: skip
    return RunPlace(run_router, hub, bool(asked_by), folder, asked_by, credentials_run)


def _placement(merged: BusConfig, labels: Mapping[str, str]) -> tuple[str | None, str | None]:
    """(router, hub) of the flag's, the environment's or [bus]'s topology (``merged``), what
    formation run cannot take refused naming where it came from (``labels``)."""
    if merged.mode == "client":
        if len(merged.connect) != 1:
            raise BusConfigError(f"{labels.get('connect')}: formation run goes through one router, "
                                 f"got {list(merged.connect)}")  # fmt: skip
        return merged.connect[0], None
    if merged.connect:
        where = labels.get("connect", "connect")
        by_env = where.startswith(ENV_PREFIX) or labels.get("mode", "").startswith(ENV_PREFIX)
        client = f"{ENV_PREFIX}MODE=client" if by_env else '[bus] mode = "client"'  # it wins
        raise BusConfigError(
            f"{where} is set but formation run places its processes itself (in peer mode it is "
            f"the hub they connect to): use --router, or {client}"
        )
    if merged.listen is not None and len(merged.listen) != 1:
        raise BusConfigError(f"{labels.get('listen')}: formation run's hub listens on one "
                             f"endpoint, got {list(merged.listen)}")  # fmt: skip
    return None, merged.listen[0] if merged.listen else None


# The scenario tables an in-process run does not use, and why: what `formation run --mode
# inprocess` says of them, and what an in-process sweep refuses to vary
# (formation.sweep.experiment). runtime.clock = "lockstep" is what such a run does.
IN_PROCESS_UNUSED = {
    "bus": "an in-process run has no bus",
    "runtime": "an in-process run is lock-step, with no clock, deadline or watchdog",
}


def unused_in_process(data: Mapping[str, Any]) -> tuple[bool, list[str]]:
    """Of a scenario's raw tables ``data``: whether it has a [bus] table, and its [runtime]
    keys, that an in-process run does not use (``clock = "lockstep"`` is what it does)."""
    runtime = [k for k, v in data.get("runtime", {}).items() if (k, v) != ("clock", "lockstep")]
    return "bus" in data, runtime


def bus_variables(env: Mapping[str, str] | None = None) -> list[str]:
    """The ``FORMATION_ZENOH_*`` variables set in ``env`` (``os.environ`` if None): what an
    in-process run, which has no bus, says it does not use."""
    return sorted(name for name in (os.environ if env is None else env)
                  if name.startswith(ENV_PREFIX))  # fmt: skip


def refuse_for_sweeps(env: Mapping[str, str] | None = None) -> None:
    """:class:`~bus.session.BusConfigError` for what the runs of a sweep (as processes, several
    at once) cannot share: ``FORMATION_ZENOH_LISTEN`` (each run is the hub of its own bus, on
    a fresh port) and ``_CREDENTIALS``/``_ROLE`` (credentials are for one run; each run of a
    sweep has its own run id). ``_SECURE=1``, ``_MODE=client`` with ``_CONNECT`` and the
    tuning work for each run as for ``formation run``."""
    env = os.environ if env is None else env
    if ENV_PREFIX + "LISTEN" in env:
        raise BusConfigError(f"{ENV_PREFIX}LISTEN: a sweep's runs go on at once, each the hub of "
                             "its own bus on a fresh port (one endpoint for all would collide): "
                             "unset it for formation sweep")  # fmt: skip
    for var in (CREDENTIALS_VAR, ROLE_VAR):
        if var in env:
            raise BusConfigError(f"{var}: credentials are for one run, and each run of a sweep "
                                 f"has its own run id ({SECURE_VAR}=1 makes each secure with "
                                 "credentials of its own): unset it for formation sweep")  # fmt: skip
