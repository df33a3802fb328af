"""The hot modules compiled by mypyc: an accelerator, never a different result.

``python3 dev.py demo`` and ``python3 dev.py install`` build it when it is due (no build,
or a hot source changed) and the machine can (a C compiler and Python's headers), and say
in one line when it cannot; ``python3 dev.py compile`` builds it on demand. It compiles
:data:`HOT_MODULES` (the per-tick code: the motion controllers, the agent's step, the
world's step, the inboxes, the loops) with mypyc into ``build/compiled/`` and installs a
``.pth`` hook into the venv, so every Python of the venv (the command, the plant and agent
processes, sweep workers) loads them instead of the sources. The same source runs, as C:
measured bit for bit equal, about 3x faster in process (docs/speed.md). ``python3 dev.py
compile --remove`` removes both.

A build is used only while it is the build of the sources in the checkout: the manifest
holds each module's SHA-256, and one changed source turns the whole build off (the
compiled modules call each other directly, so a mix would run old code). The process then
says so in one line on stderr, once per run (its children inherit the notice), and runs
the sources. ``FORMATION_COMPILED=0`` turns a fresh build off. :func:`status` says what
runs, and the run's summary records it (``code``).

This module imports nothing of the project: the hook runs at interpreter start-up.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
from pathlib import Path

TYPE_CHECKING = False  # not typing's: importing typing costs 3.5 ms at every start-up
if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from types import ModuleType
    from typing import Any

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "compiled"
MANIFEST = "manifest.json"
ENV = "FORMATION_COMPILED"  # "0": run the sources even with a fresh build
_NOTICE_ENV = "FORMATION_COMPILED_NOTICE"  # set once a process has said why it is off
HOOK_NAME = "formation_compiled.pth"
HOOK_MODULE = "formation_compiled_hook"  # this file, as the start-up hook loads it
HOT_MODULES = (
    "agents.agent", "agents.channels", "agents.dob", "agents.estimate", "agents.l1",
    "agents.motion",
    "agents.navigation", "agents.pace", "agents.protocol", "agents.relay", "agents.safe_motion",
    "agents.safety",
    "agents.stall", "agents.standoff",
    "bus.delivery", "formation.loop", "model.robot", "model.segments", "plant.clearances",
    "plant.firmware",
    "plant.obstacles", "plant.uncertainty", "plant.world",
)  # fmt: skip
# The sources a build type-checks (mypyc compiles with mypy's view of every import).
SOURCE_PACKAGES = ("agents", "bus", "dashboards", "formation", "model", "plant")

NO_BUILD = "python (no compiled build)"  # what status() says where there is none
_state = {"status": NO_BUILD}


class CompiledBuildError(RuntimeError):
    """A build that could not be made; the text says which step failed."""


def source_of(module: str, root: Path = ROOT) -> Path:
    """``agents.l1`` -> ``ROOT/agents/l1.py``."""
    return root.joinpath(*module.split(".")).with_suffix(".py")


def digest(path: Path) -> str:
    import hashlib  # only when a source's size or time changed: the hook runs at start-up

    return hashlib.sha256(path.read_bytes()).hexdigest()


def stamp(path: Path) -> list[int]:
    """Size and modification time (ns) of ``path``."""
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def stale_sources(manifest: Mapping[str, Any], root: Path = ROOT) -> list[str]:
    """The modules of ``manifest`` whose source is not the one compiled (changed or gone):
    the same size and time, or else the same SHA-256 (a checkout that touched the file)."""
    out = []
    for module, entry in manifest["modules"].items():
        src = source_of(module, root)
        if not src.is_file():
            out.append(module)
        elif stamp(src) != entry.get("stamp") and digest(src) != entry["sha256"]:
            out.append(module)
    return out


class _CompiledFinder:
    """A meta path finder for the modules of one build, ahead of the sources; each is found
    only where this process would otherwise import the very source file it was built from
    (a worktree or ``PYTHONPATH`` that puts other sources first gets those). Not derived
    from ``importlib.abc.MetaPathFinder``: importing that costs 12 ms at every start-up."""

    def __init__(self, files: Mapping[str, Path], sources: Mapping[str, Path],
                 support: Mapping[str, Path]) -> None:  # fmt: skip
        self.files, self.sources, self.support = dict(files), dict(sources), dict(support)

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        if fullname in self.support:  # the build's own runtime library
            return importlib.util.spec_from_file_location(fullname, self.support[fullname])
        file = self.files.get(fullname)
        if file is None:
            return None
        source = importlib.machinery.PathFinder.find_spec(fullname, path)
        if source is None or source.origin is None:
            return None
        if Path(source.origin).resolve() != self.sources[fullname]:
            return None
        return importlib.util.spec_from_file_location(fullname, file)


class UnreadableManifestError(ValueError):
    """A manifest that is not the one a build writes (cut short, edited by hand)."""


def read_manifest(build: Path = BUILD) -> dict[str, Any] | None:
    """The build's manifest, or None when there is no build; :class:`UnreadableManifestError`
    when it is not one a build wrote."""
    try:
        manifest = json.loads((build / MANIFEST).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise UnreadableManifestError(f"its manifest is unreadable ({exc})") from None
    modules = manifest.get("modules") if isinstance(manifest, dict) else None
    support = manifest.get("support", {}) if isinstance(manifest, dict) else None
    if not (isinstance(modules, dict)
            and all(isinstance(e, dict) and isinstance(e.get("sha256"), str)
                    and isinstance(e.get("file"), str) for e in modules.values())
            and isinstance(support, dict)
            and all(isinstance(f, str) for f in support.values())):  # fmt: skip
        raise UnreadableManifestError("its manifest is not a build's")
    return manifest


def _write_manifest(build: Path, manifest: Mapping[str, Any]) -> None:
    """Written whole or not at all: a cut write would leave every Python a broken build."""
    tmp = build / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, build / MANIFEST)


def activate(build: Path = BUILD, root: Path = ROOT, env: Mapping[str, str] | None = None) -> str:
    """Load the build's modules from now on if it is fresh; returns (and keeps, for
    :func:`status`) what runs. Called by the ``.pth`` hook at start-up."""
    try:
        return _activate(build, root, os.environ if env is None else env)
    except Exception as exc:  # at start-up: never stop Python for an accelerator
        return _notice(f"python (the compiled build could not be used: {exc})", os.environ)


def _unusable(manifest: Mapping[str, Any], build: Path, root: Path) -> str | None:
    """Why the build of ``manifest`` cannot run this checkout's sources, or None."""
    if manifest.get("python") != sys.implementation.cache_tag:
        return f"the compiled build is for {manifest.get('python')}"
    stale = stale_sources(manifest, root)
    if stale:
        names = ", ".join(str(source_of(m, Path("."))) for m in stale[:3])
        more = f" and {len(stale) - 3} more" if len(stale) > 3 else ""
        return (f"the compiled build is stale: {names}{more} changed; "
                "rebuild with `python3 dev.py install`")  # fmt: skip
    if sorted(manifest["modules"]) != sorted(HOT_MODULES):
        return ("the compiled build is of another list of hot modules; rebuild with "
                "`python3 dev.py install`")  # fmt: skip
    files = [build / e["file"] for e in manifest["modules"].values()]
    files += [build / f for f in manifest.get("support", {}).values()]
    if not all(f.is_file() for f in files):
        return "the compiled build is incomplete; rebuild it"
    return None


def _activate(build: Path, root: Path, env: Mapping[str, str]) -> str:
    try:
        manifest = read_manifest(build)
    except UnreadableManifestError as exc:
        return _notice(f"python (the compiled build is not usable: {exc})", env)
    if manifest is None:
        return _set(NO_BUILD)
    if env.get(ENV, "").strip() == "0":
        return _set(f"python ({ENV}=0)")
    problem = _unusable(manifest, build, root)
    if problem is not None:
        return _notice(f"python ({problem})", env)
    files = {m: build / e["file"] for m, e in manifest["modules"].items()}
    support = {m: build / f for m, f in manifest.get("support", {}).items()}
    # (by name: the start-up hook's copy of this module has its own class)
    if not any(type(f).__name__ == _CompiledFinder.__name__ for f in sys.meta_path):
        sources = {m: source_of(m, root).resolve() for m in files}
        sys.meta_path.insert(0, _CompiledFinder(files, sources, support))
    return _set(f"compiled (mypyc, {len(manifest['modules'])} modules)")


def status() -> str:
    """What this process runs: ``compiled (mypyc, N modules)`` or ``python (why)``: the
    start-up hook's answer, unless the hot modules this process imported are not the build's
    (other sources first on ``sys.path``: a worktree, ``PYTHONPATH``), or a build is there
    that no hook activates."""
    hook = sys.modules.get(HOOK_MODULE)
    text = hook._state["status"] if hook is not None else _state["status"]
    if text.startswith("compiled"):
        loaded = [sys.modules[m] for m in HOT_MODULES if m in sys.modules]
        if loaded and not any(_is_extension(m) for m in loaded):
            where = Path(getattr(loaded[0], "__file__", None) or "?").parent.parent
            return f"python (the sources of {where} come first on sys.path, not the build's)"
    elif hook is None and text == NO_BUILD:
        try:
            if read_manifest() is not None:
                return "python (the compiled build is not hooked into this Python: `python3 dev.py install`)"
        except UnreadableManifestError:
            pass
    return text


def running_compiled() -> bool:
    """Whether this process runs the build (:func:`status`): a hot class is then compiled,
    and a tool that wraps its methods must run on the sources instead."""
    return status().startswith("compiled")


def _is_extension(module: ModuleType) -> bool:
    file = getattr(module, "__file__", None) or ""
    return file.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))


def run_sources_instead(why: str, argv: Sequence[str] | None = None) -> None:
    """For a tool that wraps a hot class's methods (a compiled class cannot be patched):
    when this process runs the build, start the command again on the sources, saying so in
    one line; returns at once where the sources run. ``argv``: the command (default: this
    process's own); a tool's ``main(argv)`` called from other code must not pass None, or
    the caller's whole process would be replaced."""
    if not running_compiled() or os.environ.get(ENV, "").strip() == "0":
        return
    command = [sys.executable, *sys.orig_argv[1:]] if argv is None else list(argv)
    sys.stdout.flush()
    sys.stderr.write(f"formation: {why}: running the sources ({ENV}=0)\n")
    sys.stderr.flush()
    os.execve(sys.executable, command, {**os.environ, ENV: "0"})


def _set(text: str) -> str:
    _state["status"] = text
    return text


def _notice(text: str, env: Mapping[str, str]) -> str:
    """Off for a reason the user should hear: one line, once per run, said when the process
    first imports a hot module (pip, ruff or a script of the venv that runs none of them
    says nothing)."""
    if not env.get(_NOTICE_ENV) and env is os.environ:
        sys.meta_path.insert(0, _NoticeOnImport(f"formation: running the sources: "
                                                f"{text[len('python (') : -1]}\n"))  # fmt: skip
    return _set(text)


class _NoticeOnImport:
    """A meta path finder that finds nothing: it writes its line when the first hot module
    is imported, then leaves :data:`sys.meta_path`."""

    def __init__(self, line: str) -> None:
        self.line = line

    def find_spec(self, fullname: str, path: object = None, target: object = None) -> None:
        if fullname not in HOT_MODULES:
            return None
        if not os.environ.get(_NOTICE_ENV):
            sys.stderr.write(self.line)
            os.environ[_NOTICE_ENV] = "1"  # the run's children inherit it
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        return None


# -- building (dev.py compile, and dev.py demo / install when needed) ------------------------
def why_rebuild(build: Path = BUILD, root: Path = ROOT) -> str | None:
    """Why ``dev.py`` must build again (no build, an unreadable one, another Python, a hot
    source or the list :data:`HOT_MODULES` changed, a file missing), or None while the
    build is the one of the checkout's sources."""
    try:
        manifest = read_manifest(build)
    except UnreadableManifestError as exc:
        return f"the compiled build is not usable: {exc}"
    if manifest is None:
        return "no compiled build yet"
    problem = _unusable(manifest, build, root)
    return None if problem is None else problem.split(";")[0]


def hook_is_current(site: Path) -> bool:
    """Whether ``site`` holds this checkout's ``.pth`` hook, as :func:`hook_line` writes it."""
    hook = site / HOOK_NAME
    return hook.is_file() and hook.read_text() == hook_line()


def refresh_stamps(build: Path = BUILD, root: Path = ROOT) -> int:
    """Record the size and time of each source that still holds the bytes compiled but was
    touched since (a checkout, ``touch``), so that start-up compares stamps again instead
    of hashing it in every Python; returns how many were refreshed."""
    manifest = read_manifest(build)  # (called once why_rebuild found it readable)
    if manifest is None:
        return 0
    refreshed = 0
    for module, entry in manifest["modules"].items():
        src = source_of(module, root)
        if src.is_file() and stamp(src) != entry.get("stamp") and digest(src) == entry["sha256"]:
            entry["stamp"] = stamp(src)
            refreshed += 1
    if refreshed:
        _write_manifest(build, manifest)
    return refreshed


def compiler_problem(env: Mapping[str, str] | None = None) -> str | None:
    """Why mypyc cannot build on this machine (no C compiler, no Python headers, no mypyc),
    or None. The compiler is the one setuptools would call: ``$CC``, else Python's own."""
    import shlex
    import shutil
    import sysconfig

    env = os.environ if env is None else env
    words = shlex.split(env.get("CC", "")) or shlex.split(sysconfig.get_config_var("CC") or "cc")
    cc = words[0]
    if shutil.which(cc) is None:
        return f"no C compiler ({cc} not found)"
    header = Path(sysconfig.get_paths()["include"]) / "Python.h"
    if not header.is_file():
        return f"no Python headers ({header} is missing: the python3.11-dev package)"
    if importlib.util.find_spec("mypyc") is None:
        return "mypyc is not installed (pip install -e '.[compiled]')"
    return None


def build(python: str = sys.executable, out: Path = BUILD, root: Path = ROOT) -> dict[str, Any]:
    """Compile :data:`HOT_MODULES` of ``root`` with mypyc into ``out``; returns the manifest.

    The sources are copied to a temporary folder and compiled there (mypyc writes its
    extensions next to the sources), so the checkout keeps no extension that would shadow
    its own sources. The new build is put together next to ``out`` and swapped in whole:
    a run that started on the old one finds its files until the swap."""
    import shutil  # the build's imports: not at start-up, where the hook imports this module
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="formation-mypyc-") as tmp:
        work = Path(tmp)
        for pkg in SOURCE_PACKAGES:
            shutil.copytree(root / pkg, work / pkg, ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy2(root / "pyproject.toml", work / "pyproject.toml")
        files = [str(source_of(m, Path("."))) for m in HOT_MODULES]
        proc = subprocess.run([python, "-m", "mypyc", *files], cwd=work, capture_output=True,
                              text=True)  # fmt: skip
        if proc.returncode != 0:
            errors = [ln for ln in proc.stdout.splitlines() if ": error:" in ln]
            why = "; ".join(errors[:3]) or (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise CompiledBuildError(f"mypyc failed: {why}")
        staging = out.with_name(out.name + ".new")
        if staging.exists():
            shutil.rmtree(staging)
        staging.mkdir(parents=True)
        modules: dict[str, Any] = {}
        suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
        for m in HOT_MODULES:
            rel = Path(*m.split(".")).with_suffix("")
            ext = work / f"{rel}{suffix}"
            if not ext.is_file():
                raise CompiledBuildError(f"mypyc wrote no extension for {m} ({ext.name})")
            dest = staging / f"{rel}{suffix}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ext, dest)
            # The bytes compiled (the copy's); the checkout's size and time only if it still
            # holds them (a source edited during the build must read as stale).
            compiled_sha, src = digest(source_of(m, work)), source_of(m, root)
            modules[m] = {"file": str(dest.relative_to(staging)), "sha256": compiled_sha}
            if digest(src) == compiled_sha:
                modules[m]["stamp"] = stamp(src)
        support = {}  # the build's shared runtime: one top-level module the others import
        for ext in work.glob(f"*__mypyc{suffix}"):
            shutil.copy2(ext, staging / ext.name)
            support[ext.name[: -len(suffix)]] = ext.name
    manifest = {"python": sys.implementation.cache_tag, "modules": modules, "support": support}
    _write_manifest(staging, manifest)
    old = out.with_name(out.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if out.exists():
        os.replace(out, old)
    os.replace(staging, out)
    shutil.rmtree(old, ignore_errors=True)
    return manifest


def hook_line(module_file: Path | None = None) -> str:
    """The ``.pth`` line that activates the build in every Python of the venv. It loads this
    file by its path (as :data:`HOOK_MODULE`), not through ``sys.path``, which a worktree
    or ``PYTHONPATH`` may point at other sources; a failure there must not stop Python."""
    module_file = module_file or Path(__file__).resolve()
    # One line (a .pth runs lines that start with "import"); a checkout moved or deleted
    # leaves the hook doing nothing instead of an error at every start of Python.
    return (
        "import os, sys, importlib.util as u; "
        f"f = {str(module_file)!r}; "
        f"s = u.spec_from_file_location({HOOK_MODULE!r}, f) if os.path.isfile(f) else None; "
        "m = s and u.module_from_spec(s); "
        "s and (sys.modules.__setitem__(s.name, m), s.loader.exec_module(m), m.activate())\n"
    )


def install_hook(site_packages: Path) -> Path:
    """Write the ``.pth`` hook into ``site_packages``; returns its path."""
    path = site_packages / HOOK_NAME
    path.write_text(hook_line())
    return path


def _build_if_needed(site: Path) -> int:
    """``--if-needed``: build when :func:`why_rebuild` says so and :func:`compiler_problem`
    allows, hook a fresh build that is not hooked, say in one line what runs."""
    why = why_rebuild()
    if why is None:
        refresh_stamps()
        hooked = "" if hook_is_current(site) else f"; hooked into {install_hook(site)}"
        print(f"formation: the compiled build is up to date ({BUILD}){hooked}")
        return 0
    problem = compiler_problem()
    if problem is not None:
        print(f"formation: {problem}: the sources run, 2-3x slower in process (docs/speed.md)",
              file=sys.stderr)  # fmt: skip
        return 0
    print(f"formation: compiling {len(HOT_MODULES)} hot modules with mypyc ({why}; "
          "1.5-2.5 minutes; FORMATION_COMPILED=0 skips it)", flush=True)  # fmt: skip
    _build_and_hook(site, "; the sources run")
    return 0


def _build_and_hook(site: Path, after_failure: str = "") -> bool:
    """Build, hook into ``site`` and say so in one line; False, said why, when mypyc failed."""
    import time

    t0 = time.perf_counter()
    try:
        manifest = build()
    except CompiledBuildError as exc:
        print(f"formation: no compiled build: {exc}{after_failure}", file=sys.stderr)
        return False
    hook = install_hook(site)
    print(f"formation: {len(manifest['modules'])} modules compiled by mypyc into {BUILD} in "
          f"{time.perf_counter() - t0:.0f} s; hook {hook}")  # fmt: skip
    return True


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m formation.compiled [--remove | --if-needed]`` (what ``dev.py compile``
    runs): build and hook into this interpreter's site-packages, or remove both; with
    ``--if-needed`` (``dev.py demo`` and ``install``) build only when :func:`why_rebuild`
    says so and :func:`compiler_problem` does not forbid it, and never fail: the sources
    run instead, as the line printed says."""
    import sysconfig

    args = list(sys.argv[1:] if argv is None else argv)
    site = Path(sysconfig.get_paths()["purelib"])
    if args == ["--remove"]:
        (site / HOOK_NAME).unlink(missing_ok=True)
        if BUILD.exists():
            import shutil

            shutil.rmtree(BUILD)
        print("formation: compiled build removed; the sources run")
        return 0
    if args not in ([], ["--if-needed"]):
        print(f"usage: python -m formation.compiled [--remove | --if-needed] (got "
              f"{' '.join(args)})", file=sys.stderr)  # fmt: skip
        return 2
    if args:  # dev.py demo / install: never fails them, the sources run instead
        try:
            return _build_if_needed(site)
        except Exception as exc:  # a disk, permission or build error: one line
            print(f"formation: no compiled build ({type(exc).__name__}: {exc}); the sources run",
                  file=sys.stderr)  # fmt: skip
            return 0
    return 0 if _build_and_hook(site) else 1


if __name__ == "__main__":
    raise SystemExit(main())
