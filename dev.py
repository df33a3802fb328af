#!/usr/bin/env python3
"""Set-up and everyday commands with nothing but Python 3.11 and pip.

python3 dev.py demo    # create .venv, install, run the paper's scenario (summary + figures)
python3 dev.py test    # create .venv, install with test extras; ruff, ruff format, mypy, pytest
python3 dev.py check   # the static checks alone: ruff, ruff format --check, mypy
python3 dev.py bench   # the benchmarks (they print figures; they are not tests)
python3 dev.py compile [--remove]   # opt-in: the hot modules compiled by mypyc (needs a C
                                    # compiler; formation/compiled.py), or back to the sources
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PACKAGES = ("formation", "agents", "plant", "bus", "dashboards", "model")


def sh(*cmd: str | Path) -> None:
    print("+", " ".join(map(str, cmd)), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def ensure_venv(extras: str = "") -> None:
    if not (BIN / "python").exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
    spec = f".[{extras}]" if extras else "."
    sh(BIN / "python", "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "-e", spec)
    # An editable install leaves the project's modules uncompiled, and with
    # PYTHONDONTWRITEBYTECODE set no process caches them: every plant and agent process
    # of a run would compile them again (0.2 s of its start-up). Compiled once here.
    sh(BIN / "python", "-m", "compileall", "-q", *PACKAGES)


def check() -> None:
    """The static checks CI runs before the tests (configured in pyproject.toml)."""
    sh(BIN / "ruff", "check", ".")
    sh(BIN / "ruff", "format", "--check", ".")
    sh(BIN / "python", "-m", "mypy")


def main(argv: list[str]) -> int:
    what = argv[0] if argv else "help"
    rest = argv[1:]
    try:
        if what == "demo":
            ensure_venv()
            sh(BIN / "formation", "run", "paper", *rest)
        elif what == "test":
            ensure_venv("test")
            check()
            # Test files run in parallel on up to 4 cores (pytest-xdist); the groups are
            # in tests/conftest.py (a file per group, the distributed runs in one).
            sh(BIN / "python", "-m", "pytest", "-q", "-n", "auto", "--maxprocesses", "4",
               "--dist", "loadgroup", *rest)  # fmt: skip
        elif what == "check":
            ensure_venv("test")
            check()
        elif what == "compile":
            ensure_venv("test")  # mypyc comes with mypy, a test extra
            sh(BIN / "python", "-m", "formation.compiled", *rest)
        elif what == "bench":
            ensure_venv("test")
            for script in sorted((ROOT / "benchmarks").glob("bench_*.py")):
                sh(BIN / "python", script)
        else:
            print(__doc__)
            return 0 if what == "help" else 2
    except subprocess.CalledProcessError as exc:
        return exc.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
