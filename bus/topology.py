"""Who connects to whom: endpoints and the bus configuration of each process of a run.

A run is a hub (the launcher, or a router in client mode) and members that connect to it;
:func:`process_config` turns a process's flags and the scenario's ``[bus]`` into its
:class:`~bus.session.BusConfig`, the same way for the plant, the agents and the recorder.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from typing import Any

from bus.session import TUNING, BusConfig, BusConfigError


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago.

    The port is released before returning, so another process could take it
    in between; good enough for tests and launchers on one machine.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int | None = None, *, secure: bool = False) -> str:
    """``tcp/127.0.0.1:<port>`` (``tls/`` if ``secure``), on a fresh free port if none given."""
    proto = "tls" if secure else "tcp"
    return f"{proto}/127.0.0.1:{free_tcp_port() if port is None else port}"


def hub_config(endpoint: str, **kw: Any) -> BusConfig:
    """Peer config for the process that owns the fixed endpoint (plant/launcher)."""
    return BusConfig(listen=(endpoint,), **kw)


def member_config(endpoint: str, **kw: Any) -> BusConfig:
    """Peer config for a process that joins through the hub at ``endpoint``."""
    return BusConfig(connect=(endpoint,), **kw)


def client_config(router: str, **kw: Any) -> BusConfig:
    """Client config for a process that talks only through ``router``."""
    return BusConfig(mode="client", connect=(router,), **kw)


def tuning_of(base: BusConfig | None, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """What a process takes from a run's base configuration (a scenario's ``[bus]``, defaults
    if None) whatever its place in the topology (member, hub or router client): its
    :data:`~bus.session.TUNING` (the link lease, the low-latency and shared-memory
    transports, Zenoh's threads), each ``FORMATION_ZENOH_*`` variable of these that is set
    in ``env`` (``os.environ`` if None) winning over the base, as in :meth:`BusConfig.resolve`
    (:meth:`BusConfig.with_env_tuning`)."""
    tuned = (base if base is not None else BusConfig()).with_env_tuning(env)
    return {name: getattr(tuned, name) for name in TUNING}


def process_config(
    connect: str | None,
    router: str | None,
    listen: str | None,
    base: BusConfig | None,
    credentials: str | os.PathLike[str] | None = None,
    role: str | None = None,
    run_id: str | None = None,
) -> BusConfig:
    """The bus configuration of one process of a run (plant, agent, recorder): from its
    flags (``--router``, ``--connect``, ``--listen``) with the base's tuning, the
    environment's tuning variables winning (:func:`tuning_of`), else the base (a scenario's
    ``[bus]``, defaults if None) with the whole ``FORMATION_ZENOH_*`` environment over it; with
    ``credentials`` (the run's folder) secure as ``role``, for ``run_id`` if given."""
    if credentials is not None and role is None:
        raise BusConfigError("secure mode needs the process's role for its credentials")
    secure = credentials is not None
    tuning = tuning_of(base)
    if router:
        cfg = client_config(router, secure=secure, **tuning)
    elif connect:
        cfg = member_config(connect, secure=secure, **tuning)
    elif listen:
        cfg = hub_config(listen, secure=secure, **tuning)
    else:
        cfg = BusConfig.from_env(base=base) if base else BusConfig.from_env()
    if credentials is not None and role is not None:
        return cfg.with_credentials(credentials, role, run_id=run_id)
    return cfg
