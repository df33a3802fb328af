"""Where ``formation run`` puts its processes, and whether the run is secure.

From the launcher's flags (``--router``, ``--secure``, ``--credentials``), the environment
(``FORMATION_ZENOH_MODE``, ``_LISTEN``, ``_CONNECT``, ``_SECURE``, ``_CREDENTIALS`` with
``_ROLE``) and the scenario's ``[bus]``, the launcher's own place in the run deciding every
child's (a child is placed by the flags the launcher gives it):

* **placement**: a flag wins over the environment, which wins over ``[bus]``, as for the
  tuning variables. ``MODE=client`` with ``CONNECT`` (one router) is ``--router``; ``LISTEN``
  (one endpoint) is the hub the launcher listens on; what ``formation run`` cannot do
  (``MODE=router``, ``CONNECT`` in peer mode, where the launcher is the hub the others
  connect to, an empty ``LISTEN``, several endpoints) is refused, the variable named.
* **secure mode**: asked for by any of ``--secure``, ``--credentials``, ``[bus] secure =
  true``, ``FORMATION_ZENOH_SECURE=1`` or ``FORMATION_ZENOH_CREDENTIALS``. ``SECURE=0``
  with any other of them is a conflict and refused, never a silent downgrade nor a silent
  upgrade. ``FORMATION_ZENOH_CREDENTIALS`` is the run's credentials folder, as
  ``--credentials``; ``FORMATION_ZENOH_ROLE`` must then be ``launcher`` (the role of
  ``formation run``'s own process), and a ``--credentials`` naming another folder is refused.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, replace

from bus import keys
from bus.session import ENV_PREFIX, BusConfig, BusConfigError
from bus.topology import CREDENTIALS_VAR, ROLE_VAR, SECURE_VAR, security_of

# What the launcher's children do not inherit: it places them by flags (--connect/--router,
# --credentials). They do inherit the tuning variables, which apply to every process of a run.
PLACED_BY_FLAGS = (
    *(ENV_PREFIX + name for name in ("MODE", "LISTEN", "CONNECT")),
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


def run_place(base: BusConfig | None, *, router: str | None = None, secure: bool = False,
              credentials: str | os.PathLike[str] | None = None,
              env: Mapping[str, str] | None = None) -> RunPlace:  # fmt: skip
    """The run's place from the flags (``router``, ``secure``, ``credentials``), the
    environment (``os.environ`` if None) and ``base`` (the scenario's ``[bus]``, or None);
    :class:`~bus.session.BusConfigError` naming the variable, flag or key for what cannot be."""
    env = os.environ if env is None else env
    flags = ("--secure",) if secure else ()
    asked_by, folder = security_of(base, keys.LAUNCHER, flags, credentials, env)
    # The environment over [bus], as BusConfig.resolve, secure as decided (no conflict left):
    # a secure run's endpoints are tls/, a plain one's are not, wherever they come from.
    decided = replace(base if base is not None else BusConfig(), secure=bool(asked_by))
    merged = BusConfig.from_env(env, decided)
    run_router, hub = _placement(merged, env, router)
    return RunPlace(run_router, hub, bool(asked_by), folder, asked_by)


def _placement(
    merged: BusConfig, env: Mapping[str, str], router: str | None
) -> tuple[str | None, str | None]:
    """(router, hub): the flag's router, else the environment's or [bus]'s topology."""
    if router:
        return router, None
    mode, listen, connect = (ENV_PREFIX + n in env for n in ("MODE", "LISTEN", "CONNECT"))
    if merged.mode == "router":
        where = f"{ENV_PREFIX}MODE=router" if mode else '[bus] mode = "router"'
        raise BusConfigError(f"{where} is for `formation router`; a run is peer (the launcher "
                             "is the hub) or client of a router")  # fmt: skip
    if merged.mode == "client":
        if connect and len(merged.connect) != 1:
            raise BusConfigError(f"{ENV_PREFIX}CONNECT: formation run goes through one router, "
                                 f"got {list(merged.connect)}")  # fmt: skip
        return merged.connect[0], None
    if connect and merged.connect:
        raise BusConfigError(
            f"{ENV_PREFIX}CONNECT is set but formation run places its processes itself (in peer "
            f"mode it is the hub they connect to): use --router, or {ENV_PREFIX}MODE=client"
        )
    if listen and len(merged.listen or ()) != 1:
        raise BusConfigError(f"{ENV_PREFIX}LISTEN: formation run's hub listens on one "
                             f"endpoint, got {list(merged.listen or ())}")  # fmt: skip
    return None, merged.listen[0] if merged.listen else None
