"""The threads Zenoh runs on in a process (:attr:`bus.session.BusConfig.threads`).

Zenoh does its async work on runtimes of its own (receive, transmit, accept, application,
network), configured by the ``ZENOH_RUNTIME`` environment variable (RON) when the process's
first session opens, and never again. :func:`claim_runtime` sets it from ``threads`` just
before that first session (:func:`bus.session.open_session`), and refuses what could not
take effect: a later session asking for another count, or a ``ZENOH_RUNTIME`` that the user
set and that says otherwise. A value in :func:`zenoh_runtime`'s own form is one a parent
process of the run set (children inherit ``os.environ``): it is replaced, so every process
runs its own configuration's count. Why 1 by default: bus/README.md, "Zenoh's threads".
"""

from __future__ import annotations

import os
import re

RUNTIME_ENV = "ZENOH_RUNTIME"
MAX_THREADS = 64


def zenoh_runtime(threads: int) -> str | None:
    """The ``ZENOH_RUNTIME`` for ``threads``: the accept, application and network runtimes
    handed over to the receive runtime, which gets ``threads`` workers; None for 0 (Zenoh's
    own). The transmit runtime keeps its own thread: a receive that waits on a full transmit
    queue (CongestionControl.BLOCK, a router forwarding to a slow peer) would otherwise wait
    on the thread that has to drain it (measured: a router's peers lost their lease)."""
    if threads == 0:
        return None
    others = ", ".join(f"{name}: (handover: rx)" for name in ("app", "acc", "net"))
    return f"(rx: (worker_threads: {threads}), {others})"


def _own_form(value: str) -> bool:
    """Whether ``value`` is what :func:`zenoh_runtime` writes for some count."""
    count = re.match(r"\(rx: \(worker_threads: (\d+)\)", value)
    return count is not None and value == zenoh_runtime(int(count.group(1)))


_in_force: list[str | None] = []  # what this process's first session ran with


def claim_runtime(threads: int) -> str | None:
    """Set ``ZENOH_RUNTIME`` for ``threads`` if no session of this process has opened yet;
    returns why it cannot take effect (a ``threads:`` message), or None."""
    wanted = zenoh_runtime(threads)
    current = os.environ.get(RUNTIME_ENV)
    if not _in_force and current is not None and _own_form(current):
        del os.environ[RUNTIME_ENV]  # a parent's (see the module docstring), not the user's
        current = None
    if _in_force:
        runs = _in_force[0]
        if wanted is None or wanted == runs:
            return None
        what = "its own runtimes" if runs is None else f"{RUNTIME_ENV}={runs!r}"
        return (f"threads: {threads} asked, but this process's Zenoh already runs with {what} "
                "(read once per process, at its first session)")  # fmt: skip
    if wanted is not None and current is not None and current != wanted:
        return (f"threads: {threads} and {RUNTIME_ENV}={current!r} in the environment "
                f"disagree; unset {RUNTIME_ENV}, or set threads = 0 ([bus] threads, "
                "FORMATION_ZENOH_THREADS) to keep it")  # fmt: skip
    if wanted is not None:
        os.environ[RUNTIME_ENV] = wanted  # the children started from here inherit it too
    _in_force.append(wanted if wanted is not None else current)
    return None
