"""Runs as Dask tasks: an embedded LocalCluster or a real cluster, one code path.

:func:`connect` gives a ``distributed.Client``: to a ``LocalCluster`` of worker processes
sized to the machine (runs are CPU-bound Python, so processes with one thread each, not
threads), or to the scheduler at ``--scheduler tcp://HOST:8786`` of a cluster started with
``dask scheduler`` / ``dask worker``. :func:`execute` is the task: it rebuilds the run's
scenario from the base scenario's text (shipped with the task, parsed once per worker, so
workers need no copy of the files) and the run's overrides, runs it and returns its row.

A run that raises is a failed row (the error and its traceback), so the sweep goes on. A
worker that dies (killed, out of memory, a segfault) loses only the task it was running:
the scheduler gives it to another worker, and only a task that kills
``distributed.scheduler.allowed-failures`` workers (3 by default) comes back as a failed
row. Nothing in a row depends on the worker but its ``worker`` column.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib
import json
import logging
import os
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation.sweep.plan import RunSpec

log = logging.getLogger("formation.sweep")
PROJECT_PACKAGES = ("agents", "bus", "dashboards", "formation", "model", "plant")
_ROOT = Path(__file__).resolve().parent.parent.parent


class EngineError(RuntimeError):
    """The cluster cannot be used (no scheduler there, no workers, other code)."""


@dataclass(frozen=True)
class RunTask:
    """What a worker needs for one run: small, picklable, no paths it must open."""

    spec: RunSpec
    scenario_source: str  # the base scenario's path on the submitting machine (messages)
    scenario_text: str  # its TOML text
    mode: str
    metrics: tuple[str, ...]
    session: int = 0
    runner: str = "formation.api:run"  # "module:function"; tests swap in crashing runners


# -- the task ---------------------------------------------------------------------------
def execute(task: RunTask) -> dict[str, Any]:
    """Run one task on a worker; always a row, ok or failed (see :func:`ok_row`)."""
    t0 = time.perf_counter()
    try:
        if task.mode == "processes":  # this worker's environment, as run_sweep checked its own
            from formation.placement import refuse_for_sweeps

            refuse_for_sweeps()
        scenario = scenario_of(task.scenario_source, task.scenario_text, task.spec.overrides)
        summary = _runner(task.runner)(scenario, task.spec.seed, mode=task.mode)
        row = ok_row(task, summary)
    except Exception as exc:  # a crashing run is a row, not the end of the sweep
        row = failed_row(task, exc, traceback.format_exc())
    row["run_time_s"] = time.perf_counter() - t0
    row["worker"] = _worker_address()
    row["code"] = _code()[:12]
    return row


@functools.lru_cache(maxsize=1)
def _code() -> str:
    return code_fingerprint()


def scenario_of(source: str, text: str, overrides: dict[str, Any]):
    """``formation.scenario.load(source, overrides)``, from text parsed once per worker.

    The same steps as ``load``: the overrides set in the TOML tables, then ``parse``, so a
    bad value names ``source`` and the key exactly as ``formation run`` would.
    """
    from formation.scenario import parse

    # parse copies the tables and applies (and records) the overrides, as load does.
    return parse(_parsed(source, text), source, overrides)


@functools.lru_cache(maxsize=8)
def _parsed(source: str, text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


@functools.lru_cache(maxsize=8)
def _runner(spec: str) -> Callable:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def ok_row(task: RunTask, summary: dict[str, Any]) -> dict[str, Any]:
    """A finished run's row: identity, parameters, the kept metrics, wall time, digest."""
    from formation.sweep.metrics import flatten, select

    row = _row_head(task, "ok", "")
    row["controller"] = summary.get("controller", task.spec.controller)
    row.update(select(flatten(summary), task.metrics))
    row["wall_time_s"] = summary.get("wall_time_s")
    row["final_state_digest"] = summary.get("final_state_digest")
    return row


def failed_row(task: RunTask, exc: BaseException | str, tb: str = "") -> dict[str, Any]:
    """A run that did not finish: its error in one line (and the traceback in its file)."""
    error = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
    row = _row_head(task, "failed", " ".join(error.split()))
    row["traceback"] = tb
    return row


def _row_head(task: RunTask, status: str, error: str) -> dict[str, Any]:
    s = task.spec
    return {
        "run_id": s.run_id,
        "point": s.point,
        "replicate": s.replicate,
        "seed": s.seed,
        "controller": s.controller,
        "status": status,
        "error": error,
        **s.params,
        "overrides": json.dumps(s.overrides, sort_keys=True),
        "session": task.session,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"local:{os.getpid()}"


# -- the workers --------------------------------------------------------------------------
def code_fingerprint() -> str:
    """sha256 of the project's Python sources: workers must run the code the client runs."""
    import importlib.util

    h = hashlib.sha256()
    for pkg in PROJECT_PACKAGES:
        found = importlib.util.find_spec(pkg)
        if found is None or not found.submodule_search_locations:
            h.update(f"{pkg}:missing".encode())
            continue
        root = Path(next(iter(found.submodule_search_locations)))
        for path in sorted(root.rglob("*.py")):
            h.update(f"{pkg}/{path.relative_to(root).as_posix()}".encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def warm_up(embedded: bool = False) -> dict[str, Any]:
    """Import the project once per worker (not per task) and say what it runs.

    ``embedded`` is for the embedded cluster's workers: a terminal's Ctrl-C reaches the
    whole process group, and the client, not each worker, decides how to stop (it cancels
    the running tasks and closes the cluster); the workers' own warnings about the tasks
    cancelled then are noise on the user's terminal.
    """
    if embedded:
        import logging
        import signal
        import threading

        logging.getLogger("distributed").setLevel(logging.ERROR)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
    import scipy.signal  # noqa: F401  (imported lazily by every run's summary)

    import formation.api  # noqa: F401  (the import is the point)
    import formation.inprocess  # noqa: F401
    import formation.scenario  # noqa: F401
    import formation.summary  # noqa: F401

    try:
        from distributed import get_worker

        nthreads = get_worker().state.nthreads
    except (ImportError, ValueError, AttributeError):
        nthreads = 1
    return {"pid": os.getpid(), "code": code_fingerprint(), "nthreads": nthreads}


try:
    from distributed.diagnostics.plugin import WorkerPlugin
except ImportError:  # pragma: no cover - distributed is a dependency of the sweep
    WorkerPlugin = object  # type: ignore[misc,assignment]


class WarmUp(WorkerPlugin):
    """Runs :func:`warm_up` on every worker, including workers that join or restart later."""

    name = "formation-sweep-warm-up"

    def __init__(self, embedded: bool = False):
        self.embedded = embedded

    def setup(self, worker) -> None:
        warm_up(self.embedded)


def machine_workers() -> int:
    """Worker processes for this machine: one per usable core."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def connect(
    scheduler: str | None = None,
    workers: int | None = None,
    wait_s: float = 30.0,
    processes_mode: bool = False,
) -> Iterator[Any]:
    """A Dask client: to ``scheduler``, or to an embedded LocalCluster of ``workers``.

    Closes what it opened (client, then cluster and its worker processes) however the
    block ends, Ctrl-C included. ``processes_mode`` lets the embedded workers have
    children (runs with mode = "processes" start a plant and agents per run).
    """
    import logging

    import dask
    from distributed import Client, LocalCluster

    # Dask's own INFO lines (scheduler, nanny, comms) would bury the progress bar; a dead
    # or restarted worker is still a WARNING and shows.
    logging.getLogger("distributed").setLevel(logging.WARNING)
    cluster = client = None
    try:
        if scheduler is None:
            n = workers or machine_workers()
            config = {"distributed.worker.daemon": not processes_mode}
            with dask.config.set(config):
                cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",  # any free port: never clash with another cluster
                )
            client = Client(cluster)
            client.register_plugin(WarmUp(embedded=True))
        else:
            _reachable(scheduler)
            try:
                client = Client(scheduler, timeout=wait_s)
            except OSError as exc:
                raise EngineError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
            client.register_plugin(WarmUp())
            try:
                client.wait_for_workers(1, timeout=wait_s)
            except TimeoutError:
                raise EngineError(
                    f"--scheduler {scheduler}: no worker joined within {wait_s:g} s"
                ) from None
        check_workers(client)
        yield client
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.close(timeout=10)
        if cluster is not None:
            # Workers still inside a cancelled run (Ctrl-C) do not stop by themselves; the
            # nanny kills them after a few seconds and says so: expected here, not news.
            logging.getLogger("distributed.nanny").setLevel(logging.ERROR)
            with contextlib.suppress(Exception):
                cluster.close(timeout=10)


def _reachable(scheduler: str, timeout_s: float = 5.0) -> None:
    """Fail in one line, at once, when nothing listens at a tcp:// scheduler address.

    (Dask's client would retry until its timeout; a refused connection will not heal.)
    """
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    if url.scheme != "tcp":
        return  # tls://, ucx://, ...: let Dask's client handle them
    try:
        host, port = url.hostname, url.port
    except ValueError:
        host = port = None
    if not host or not port:
        raise EngineError(f"--scheduler {scheduler}: expected tcp://HOST:PORT")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise EngineError(
            f"--scheduler {scheduler}: cannot connect ({exc.strerror or exc})"
        ) from None


def check_workers(client) -> dict[str, Any]:
    """Every worker imports the project and runs the same code as this process.

    Results never depend on which worker ran them only if the workers run the same
    code; a worker with other sources is refused rather than mixed into the table.
    """
    here = code_fingerprint()
    try:
        info = client.run(warm_up)
    except Exception as exc:
        raise EngineError(
            f"workers cannot import the project: {type(exc).__name__}: {exc}"
        ) from None
    for address, w in sorted(info.items()):
        if w.get("nthreads", 1) > 1:
            log.warning(
                "worker %s runs %d threads: runs are CPU-bound Python and share its interpreter lock; start workers with --nthreads 1",
                address,
                w["nthreads"],
            )  # noqa: E501
        if w["code"] != here:
            raise EngineError(
                f"worker {address} runs other formation code (sources {w['code'][:12]}, "
                f"here {here[:12]}): install the same version on every worker"
            )
    return info


def cluster_size(client) -> int:
    """Threads across the cluster's workers (runs at once)."""
    return sum(
        w.get("nthreads", 1) for w in client.scheduler_info(n_workers=-1)["workers"].values()
    )


# -- running tasks --------------------------------------------------------------------------
def run_tasks(
    client,
    tasks: list[RunTask],
    on_row: Callable[[dict[str, Any]], None],
) -> bool:
    """Submit ``tasks`` and hand every finished row to ``on_row`` as it arrives.

    Returns True when all ran, False when interrupted (Ctrl-C): then every task that had
    already finished on a worker is still fetched and handed over, the rest cancelled.
    """
    from distributed import as_completed

    if not tasks:
        return True
    nonce = os.urandom(4).hex()  # two sweeps on one scheduler never share a key
    keys = [f"formation-sweep-{t.spec.run_id}-{nonce}" for t in tasks]
    futures = client.map(execute, tasks, key=keys, pure=False)
    by_key = {f.key: t for f, t in zip(futures, tasks)}
    handed: set[str] = set()
    try:
        for future in as_completed(futures):
            row = _row_of(future, by_key[future.key])
            if row is not None:
                on_row(row)
            handed.add(future.key)
        return True
    except KeyboardInterrupt:
        for future in futures:
            if future.key not in handed and future.status in ("finished", "error"):
                with contextlib.suppress(Exception):
                    row = _row_of(future, by_key[future.key])
                    if row is not None:
                        on_row(row)
        with contextlib.suppress(Exception):
            client.cancel(futures, force=True)
        return False


def _row_of(future, task: RunTask) -> dict[str, Any] | None:
    """The task's row, a failed row if the task itself failed (e.g. it killed workers), or
    None if it was cancelled (no row: the run is not done and a resume runs it)."""
    if future.status == "cancelled":
        return None
    if future.status == "error":
        exc = future.exception()
        if type(exc).__name__ == "KilledWorker":
            exc = f"KilledWorker: the run killed every worker that tried it ({exc})"
        row = failed_row(task, exc, "".join(traceback.format_tb(future.traceback()) or []))
        row["worker"] = ""
        return row
    return future.result()
