"""A Zenoh router (``formation router``): what a client-mode run's processes connect to.

It listens on one endpoint, its argument, and forwards; it connects to no one. Of the
``FORMATION_ZENOH_*`` variables it takes the tuning (``_LEASE_MS`` unless ``--lease-ms``
is given, ``_LOWLATENCY``, ``_SHARED_MEMORY``, ``_THREADS``: as every process of a run) and
secure mode's (``_SECURE``, ``_CREDENTIALS`` with ``_ROLE=router``, read by the command:
:func:`bus.topology.credentials_of`); ``_MODE`` other than ``router``, ``_LISTEN`` and
``_CONNECT`` place a process and are refused, one line naming the variable (a router's place
is its argument). Every one is checked before anything opens.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from bus.security import SecureConfig
from bus.session import ENV_PREFIX, BusConfig, BusConfigError, env_values
from bus.topology import open_listening


def router_config(listen_endpoint: str, **kw: Any) -> BusConfig:
    """Router config listening on ``listen_endpoint``."""
    return BusConfig(mode="router", listen=(listen_endpoint,), **kw)


def refuse_placement(env: Mapping[str, str] | None = None) -> None:
    """:class:`BusConfigError` for a ``FORMATION_ZENOH_MODE``, ``_LISTEN`` or ``_CONNECT`` in
    ``env`` (``os.environ`` if None) that a router cannot take: they would do nothing."""
    env = os.environ if env is None else env
    mode = env_values(env, ("mode",)).get("mode")  # its one parser: a bad value named
    if mode is not None and mode != "router":
        raise BusConfigError(f"{ENV_PREFIX}MODE={mode}: formation router is a router; "
                             "unset it for this command")  # fmt: skip
    if ENV_PREFIX + "LISTEN" in env:
        raise BusConfigError(f"{ENV_PREFIX}LISTEN: formation router listens on its argument "
                             "(e.g. tcp/127.0.0.1:7447); unset it for this command")  # fmt: skip
    if ENV_PREFIX + "CONNECT" in env:
        raise BusConfigError(f"{ENV_PREFIX}CONNECT: formation router connects to no one (its "
                             "clients connect to it); unset it for this command")  # fmt: skip


def router_bus(
    listen_endpoint: str,
    *,
    lease_ms: int | None = None,
    credentials: SecureConfig | str | os.PathLike | None = None,
    env: Mapping[str, str] | None = None,
) -> BusConfig:
    """The router's configuration: ``listen_endpoint``, the environment's tuning (``lease_ms``,
    the ``--lease-ms`` flag, wins over ``FORMATION_ZENOH_LEASE_MS``), secure with
    ``credentials``; :class:`BusConfigError` naming what cannot be."""
    refuse_placement(env)
    cfg = router_config(listen_endpoint, secure=credentials is not None).with_env_tuning(env)
    if lease_ms is not None:
        cfg = cfg.merged({"lease_ms": lease_ms}, "--lease-ms")
    if isinstance(credentials, SecureConfig):
        cfg = replace(cfg, credentials=credentials)
    elif credentials is not None:
        cfg = cfg.with_credentials(credentials, "router")
    cfg.to_zenoh()  # refuse a bad configuration before installing signal handlers
    return cfg


def run_router(
    listen_endpoint: str,
    *,
    lease_ms: int | None = None,
    stop: threading.Event | None = None,
    ready: Any = None,
    credentials: SecureConfig | str | os.PathLike | None = None,
) -> None:
    """Run a Zenoh router on ``listen_endpoint`` until ``stop`` is set.

    Without ``stop``, runs until SIGTERM or SIGINT (main thread only).
    ``ready`` (if given) is called once the router listens. With
    ``credentials`` (role ``router``'s :class:`SecureConfig`, or the run's
    credentials folder) it is a secure router: TLS only, and it enforces the
    run's access control on everything it forwards. Bad credentials, endpoints or
    ``FORMATION_ZENOH_*`` variables raise :class:`BusConfigError` before anything opens
    (:func:`router_bus`).
    """
    cfg = router_bus(listen_endpoint, lease_ms=lease_ms, credentials=credentials)
    stop = stop or _signal_event()
    with open_listening(cfg):
        if ready is not None:
            ready()
        stop.wait()


def _signal_event() -> threading.Event:
    ev = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: ev.set())
    return ev
