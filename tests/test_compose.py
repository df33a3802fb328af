"""docker-compose.yml: it parses, and every service runs a valid `formation` command.

No Docker engine runs here; the same topology (router + plant + agents in client mode)
is run on loopback by tests/test_processes.py::test_client_mode_through_a_router.
"""

from pathlib import Path

import pytest
import yaml

from formation.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent


def services():
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def test_compose_has_the_topology():
    s = services()
    assert {"router", "plant", "agent0", "agent1", "agent2", "recorder", "coordinator"} <= set(s)
    assert (ROOT / "Dockerfile").read_text().count("ENTRYPOINT") == 1


@pytest.mark.parametrize("name", sorted(services()))
def test_every_service_command_is_a_valid_formation_invocation(name):
    cmd = services()[name]["command"]
    parser = build_parser()
    args = parser.parse_args(cmd)  # SystemExit on an invalid command
    assert args.command in {"router", "plant", "agent", "run", "record"}
    if args.command != "router":
        assert getattr(args, "router", None) == "tcp/router:7447"
