"""docker-compose.sweep.yml: it parses, the sweep client runs a valid `formation sweep`, and
the scheduler and workers run valid `dask scheduler` / `dask worker` commands.

No Docker engine runs here; the same topology runs on loopback in
tests/test_sweep.py::test_a_real_scheduler_and_two_workers_give_identical_digests.
"""

import argparse
from pathlib import Path

import yaml

from formation.sweep.cli import add_all

ROOT = Path(__file__).resolve().parent.parent


def services():
    return yaml.safe_load((ROOT / "docker-compose.sweep.yml").read_text())["services"]


def test_compose_has_a_scheduler_workers_and_the_sweep():
    s = services()
    assert set(s) == {"scheduler", "worker", "sweep"}
    assert s["scheduler"]["entrypoint"] == ["dask", "scheduler"]
    assert s["worker"]["entrypoint"] == ["dask", "worker"]


def test_the_sweep_service_is_a_valid_formation_sweep_on_the_scheduler():
    cmd = services()["sweep"]["command"]
    parser = argparse.ArgumentParser(prog="formation")
    handlers = add_all(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(cmd)  # SystemExit on an invalid command
    assert args.command in handlers and args.scheduler == "tcp://scheduler:8786"
    assert (ROOT / args.experiment).is_file()


def test_the_dask_commands_parse():
    from distributed.cli.dask_scheduler import main as scheduler_main
    from distributed.cli.dask_worker import main as worker_main

    s = services()
    sched = scheduler_main.make_context("dask scheduler", list(s["scheduler"]["command"]))
    assert sched.params["port"] == "8786" and sched.params["dashboard"] is False
    worker = worker_main.make_context("dask worker", list(s["worker"]["command"]))
    assert worker.params["scheduler"] == "tcp://scheduler:8786"
    assert worker.params["nthreads"] == 1 and worker.params["n_workers"] == "-1"
