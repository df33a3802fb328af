"""Who connects to whom: endpoints and the bus configuration of each process of a run.

A run is a hub (the launcher, or a router in client mode) and members that connect to it;
:func:`process_config` turns a process's flags and the scenario's ``[bus]`` into its
:class:`~bus.session.BusConfig`, the same way for the plant, the agents and the recorder, and
:func:`security_of` decides whether a process is secure, the same way for them and the
launcher.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from bus.session import ENV_PREFIX, TUNING, BusConfig, BusConfigError, env_values, open_session
from bus.sources import name_sources

SECURE_VAR = ENV_PREFIX + "SECURE"
CREDENTIALS_VAR = ENV_PREFIX + "CREDENTIALS"
ROLE_VAR = ENV_PREFIX + "ROLE"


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


class EndpointInUseError(BusConfigError):
    """A listen endpoint's port is taken by another process."""


def open_listening(cfg: BusConfig, *, exact_threads: bool = True) -> zenoh.Session:
    """:func:`bus.session.open_session`; a listen port another process holds is said in one
    line (:class:`EndpointInUseError`), not as Zenoh's error."""
    try:
        return open_session(cfg, exact_threads=exact_threads)
    except zenoh.ZError as exc:
        if "already in use" not in str(exc):
            raise
        raise EndpointInUseError(f"cannot listen on {', '.join(cfg.listen or ())}: the port "
                                 "is taken by another process") from exc  # fmt: skip


def open_hub(
    cfg: BusConfig, picked: bool, attempts: int = 5, **kw: Any
) -> tuple[zenoh.Session, BusConfig]:
    """The hub's session and the config it listens with. A port ``picked`` a moment ago
    (:func:`loopback_endpoint`) can be taken by another process before the hub listens
    (any outgoing connection's source port comes from the same range): another is picked,
    up to ``attempts`` times. A port the user named is theirs and is not changed."""
    for attempt in range(attempts):
        try:
            return open_listening(cfg, **kw), cfg
        except EndpointInUseError:
            if not picked or attempt == attempts - 1:
                raise
            secure = cfg.listen is not None and cfg.listen[0].startswith("tls/")
            cfg = replace(cfg, listen=(loopback_endpoint(secure=secure),))
    raise AssertionError("unreachable")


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


def security_of(
    base: BusConfig | None,
    role: str | None,
    flags: Sequence[str] = (),
    credentials: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> tuple[tuple[str, ...], str | None]:
    """What asks a process of a run (as ``role``) for secure mode, and its credentials folder.

    Asking: the flags in ``flags`` (e.g. ``--secure``), ``--credentials`` (``credentials``),
    ``base``'s ``secure`` (a scenario's ``[bus]``), ``FORMATION_ZENOH_SECURE=1`` and
    ``FORMATION_ZENOH_CREDENTIALS`` (in ``env``, ``os.environ`` if None). The folder is the
    flag's or the environment's (CREDENTIALS, with ROLE ``role``). Refused, the variable
    named: ``SECURE=0`` with any of the others (never a silent downgrade nor upgrade), a ROLE
    that is not ``role``, and a flag and a variable naming two folders."""
    env = os.environ if env is None else env
    # SECURE, CREDENTIALS and ROLE alone (they do not depend on the endpoints): parsed, the
    # credentials loaded and checked, errors naming the variable.
    alone = BusConfig.from_env({k: env[k] for k in (SECURE_VAR, CREDENTIALS_VAR, ROLE_VAR)
                                if k in env})  # fmt: skip
    env_secure = env_values(env, ("secure",)).get("secure")  # None: unset
    asked = {
        **dict.fromkeys(flags, True),
        "--credentials": credentials is not None,
        "[bus] secure = true": base is not None and base.secure,
        f"{SECURE_VAR}=1": env_secure is True,
        CREDENTIALS_VAR: alone.credentials is not None,
    }
    asks = tuple(name for name, yes in asked.items() if yes)
    if env_secure is False and asks:
        raise BusConfigError(f"{SECURE_VAR}=0 but {asks[0]} asks for secure mode: unset one")
    folder = None
    if alone.credentials is not None:
        if role is not None and alone.credentials.role != role:
            raise BusConfigError(f"{ROLE_VAR}={alone.credentials.role} but this process's "
                                 f"role is {role}: set {ROLE_VAR}={role}, or unset "
                                 f"{CREDENTIALS_VAR} and {ROLE_VAR}")  # fmt: skip
        folder = str(alone.credentials.ca.parent.resolve())
    if credentials is not None:
        flag = str(Path(credentials).resolve())
        if folder is not None and flag != folder:
            raise BusConfigError(f"{CREDENTIALS_VAR}={folder} but --credentials {flag}: "
                                 "give the run one folder")  # fmt: skip
        folder = flag
    return asks, folder


def credentials_of(
    base: BusConfig | None,
    role: str | None,
    credentials: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> str | None:
    """The credentials folder of a process that has no ``--secure`` of its own (the plant, an
    agent, the recorder, a router): :func:`security_of`'s, and secure mode asked for without
    one refused, so that the process never joins unprotected while it is asked."""
    asks, folder = security_of(base, role, credentials=credentials, env=env)
    if asks and folder is None:
        raise BusConfigError(f"{asks[0]} asks for secure mode but this process has no "
                             f"credentials: --credentials DIR, or {CREDENTIALS_VAR} with "
                             f"{ROLE_VAR}")  # fmt: skip
    return folder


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
    ``[bus]``, defaults if None) with the whole ``FORMATION_ZENOH_*`` environment over it; secure
    as ``role``, for ``run_id`` if given, with ``credentials`` (``--credentials``: the run's
    folder) or ``FORMATION_ZENOH_CREDENTIALS`` (:func:`credentials_of`)."""
    secure_by = "--credentials" if credentials is not None else CREDENTIALS_VAR
    credentials = credentials_of(base, role, credentials)
    if credentials is not None and role is None:
        raise BusConfigError("secure mode needs the process's role for its credentials")
    secure = credentials is not None
    tuning = tuning_of(base)
    labels = {"connect": "--router" if router else "--connect", "listen": "--listen",
              **({"secure": secure_by} if secure else {})}  # fmt: skip
    if not (router or connect or listen):  # from_env's errors name their variables
        try:
            start = replace(base or BusConfig(), secure=secure)
        except BusConfigError as exc:  # [bus]'s endpoints and secure mode
            where = {**labels, "connect": "[bus] connect", "listen": "[bus] listen"}
            raise BusConfigError(name_sources(str(exc), where)) from None
        cfg = BusConfig.from_env(base=start)
    else:
        try:
            if router:
                cfg = client_config(router, secure=secure, **tuning)
            elif connect:
                cfg = member_config(connect, secure=secure, **tuning)
            else:
                cfg = hub_config(str(listen), secure=secure, **tuning)
        except BusConfigError as exc:  # a flag's endpoint
            raise BusConfigError(name_sources(str(exc), labels)) from None
    if credentials is not None and role is not None:
        return cfg.with_credentials(credentials, role, run_id=run_id)
    return cfg


def run_of(run_id: str | None, cfg: BusConfig) -> str:
    """The run of a process started by hand (plant, agent, recorder) with bus configuration
    ``cfg`` (:func:`process_config`): ``run_id`` (its ``--run-id``), else the run its
    credentials are for (their ``credentials.json``; a ``run_id`` they are not for was refused
    by :func:`process_config`, both named). Neither: :class:`BusConfigError`."""
    if run_id is not None:
        return run_id
    if cfg.credentials is not None:
        return cfg.credentials.run_id
    raise BusConfigError("--run-id is required (or the run's credentials, which name it: "
                         f"--credentials DIR, or {CREDENTIALS_VAR} with {ROLE_VAR})")  # fmt: skip
