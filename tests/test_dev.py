"""dev.py, the set-up commands: what decides whether the compiled build is made."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def dev(monkeypatch):
    """dev.py as a module, its commands recorded instead of run."""
    spec = importlib.util.spec_from_file_location("dev_script", ROOT / "dev.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    ran: list[tuple[str, ...]] = []
    monkeypatch.setattr(module, "sh", lambda *cmd, env=None: ran.append(tuple(map(str, cmd))))
    module.ran = ran
    return module


def test_the_build_step_runs_unless_formation_compiled_is_0(dev, monkeypatch, capsys) -> None:
    monkeypatch.delenv("FORMATION_COMPILED", raising=False)
    dev.ensure_compiled()
    assert dev.ran == [(str(dev.BIN / "python"), "-m", "formation.compiled", "--if-needed")]
    dev.ran.clear()
    monkeypatch.setenv("FORMATION_COMPILED", "0")
    dev.ensure_compiled()
    assert dev.ran == []
    assert "FORMATION_COMPILED=0: no build made" in capsys.readouterr().out


def test_install_refuses_arguments_it_would_ignore(dev, capsys) -> None:
    assert dev.main(["install", "--fast"]) == 2
    assert "dev.py install takes no arguments (got --fast)" in capsys.readouterr().err
    assert dev.ran == []
