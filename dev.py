#!/usr/bin/env python3
"""Set-up and everyday commands with nothing but Python 3.11 and pip.

python3 dev.py demo     # install (as below), run the paper's scenario (summary + figures)
python3 dev.py install  # create .venv, install, compile the hot modules with mypyc when due
                        # and a C compiler is there (FORMATION_COMPILED=0: the sources only)
python3 dev.py test     # create .venv, install with test extras; ruff, ruff format, mypy, pytest
python3 dev.py check    # the static checks alone: ruff, ruff format --check, mypy
python3 dev.py bench    # the benchmarks (they print figures; they are not tests)
python3 dev.py compile [--remove]   # the mypyc build now (formation/compiled.py), or removed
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


# dev.py says itself what runs (the build step's line): the venv's Pythons (pip, compileall,
# mypyc) need not each print a stale build's notice (formation/compiled.py).
QUIET = {**os.environ, "FORMATION_COMPILED_NOTICE": "1"}


def sh(*cmd: str | Path, env: dict[str, str] | None = None) -> None:
    print("+", " ".join(map(str, cmd)), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True, env=QUIET if env is None else env)


def ensure_venv(extras: str = "") -> None:
    if not (BIN / "python").exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
    spec = f".[{extras}]" if extras else "."
    sh(BIN / "python", "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "-e", spec)
    # An editable install leaves the project's modules uncompiled, and with
    # PYTHONDONTWRITEBYTECODE set no process caches them: every plant and agent process
    # of a run would compile them again (0.2 s of its start-up). Compiled once here.
    sh(BIN / "python", "-m", "compileall", "-q", *PACKAGES)


def ensure_compiled() -> None:
    """The mypyc build of the hot modules, made when due (formation/compiled.py); without a
    C compiler, or with ``FORMATION_COMPILED=0``, the sources run and a line says so."""
    if os.environ.get("FORMATION_COMPILED", "").strip() == "0":
        print("formation: FORMATION_COMPILED=0: no build made (runs with it set run the sources)")
        return
    sh(BIN / "python", "-m", "formation.compiled", "--if-needed")


def stale_build_env() -> dict[str, str]:
    """The tests' environment: the sources when a compiled build is there but not theirs
    (a hot source edited since), so no run prints the stale build's notice."""
    probe = "from formation import compiled; print(compiled.why_rebuild() or '')"
    out = subprocess.run([str(BIN / "python"), "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, env=QUIET)  # fmt: skip
    last = (out.stderr.strip().splitlines() or ["no output"])[-1]
    why = out.stdout.strip() if out.returncode == 0 else f"the build could not be checked: {last}"
    if why and why != "no compiled build yet":
        print(f"formation: {why}: the tests run the sources (python3 dev.py install rebuilds)")
        return {**os.environ, "FORMATION_COMPILED": "0"}
    return dict(os.environ)  # a fresh build: the tests run it (CI has none: the sources)


def check() -> None:
    """The static checks CI runs before the tests (configured in pyproject.toml)."""
    sh(BIN / "ruff", "check", ".")
    sh(BIN / "ruff", "format", "--check", ".")
    sh(BIN / "python", "-m", "mypy")


def main(argv: list[str]) -> int:
    what = argv[0] if argv else "help"
    rest = argv[1:]
    try:
        if what == "install" and rest:
            print(f"dev.py install takes no arguments (got {' '.join(rest)})", file=sys.stderr)
            return 2
        if what in ("demo", "install"):
            ensure_venv("compiled")
            ensure_compiled()
            if what == "demo":
                sh(BIN / "formation", "run", "paper", *rest)
        elif what == "test":
            ensure_venv("test")
            check()
            # Test files run in parallel on up to 4 cores (pytest-xdist); the groups are
            # in tests/conftest.py (a file per group, the distributed runs in one).
            sh(BIN / "python", "-m", "pytest", "-q", "-n", "auto", "--maxprocesses", "4",
               "--dist", "loadgroup", *rest, env=stale_build_env())  # fmt: skip
        elif what == "check":
            ensure_venv("test")
            check()
        elif what == "compile":
            if rest != ["--remove"] or not (BIN / "python").exists():
                ensure_venv("compiled")  # mypyc comes with mypy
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
