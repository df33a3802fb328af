"""Test-session set-up shared by every test module."""

from __future__ import annotations

import signal

import pytest

# The tests that send SIGINT (Ctrl-C) to a run they start expect Python's KeyboardInterrupt in
# it. A process started with SIGINT ignored passes SIG_IGN on to every child, and Python then
# installs no handler: a CI job started in the background by a non-interactive shell is such
# a process. A handler (not SIG_IGN) here means the children start with the default again.
signal.signal(signal.SIGINT, signal.default_int_handler)

# `dev.py test` runs test files in parallel (pytest-xdist, --dist loadgroup): each file is
# a group, so its module fixtures are computed once. The files that start distributed runs
# (plant and agents over Zenoh, recorders, Dask clusters) are one group, run one after the
# other on one worker: a lock-step run is checked bit for bit against the in-process run,
# and two distributed runs at once on 2 cores can starve a process past its deadline or
# its link lease.
DISTRIBUTED = {
    "test_processes.py",
    "test_hardening.py",
    "test_long.py",
    "test_security.py",
    "test_run_environment.py",
    "test_dashboards_bus.py",
    "test_dashboards_commands.py",
    "test_bus_zenoh.py",
    "test_bus_endpoint.py",
    "test_sweep.py",
}


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("distributed" if name in DISTRIBUTED else name))
