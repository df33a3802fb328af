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
    want = {
        "credentials",
        "router",
        "plant",
        "agent0",
        "agent1",
        "agent2",
        "recorder",
        "coordinator",
    }
    assert want <= set(s)
    assert (ROOT / "Dockerfile").read_text().count("ENTRYPOINT") == 1


@pytest.mark.parametrize("name", sorted(services()))
def test_every_service_command_is_a_valid_formation_invocation(name):
    cmd = services()[name]["command"]
    parser = build_parser()
    args = parser.parse_args(cmd)  # SystemExit on an invalid command
    assert args.command in {"credentials", "router", "plant", "agent", "run", "record"}
    if args.command not in ("router", "credentials"):
        assert getattr(args, "router", None) == "tls/router:7447"  # secure, through the router
        assert str(args.credentials) == "runs/compose/credentials"


def test_the_credentials_service_makes_what_the_others_use(tmp_path, monkeypatch):
    """Run the compose credentials command for real; every role the services name exists."""
    from bus.security import RunCredentials
    from formation.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(services()["credentials"]["command"]) == 0
    creds = RunCredentials.load(tmp_path / "runs/compose/credentials")
    assert set(creds.roles) == {"plant", "launcher", "recorder", "router", "agent/0", "agent/1",
                                "agent/2"}  # fmt: skip
    for role in creds.roles:
        creds.for_role(role)


def test_the_image_carries_the_compiled_build():
    """The image installs the checkout editable (the build lives in /app/build) with the
    extra that brings mypyc, and builds the hot modules: without it every container ran the
    sources, about 3x slower."""
    import tomllib

    docker = (ROOT / "Dockerfile").read_text()
    assert 'pip install --no-cache-dir -e ".[compiled]"' in docker
    assert "python -m formation.compiled --if-needed" in docker
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    assert any(dep.startswith("mypy") for dep in extras["compiled"])
