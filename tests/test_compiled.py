"""The mypyc build of the hot modules: used only while it is the build of the checkout's sources."""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from formation import compiled

FAKE = "fakehot_pkg.hot"  # a module name no other test imports
# A child Python of this venv, its build's notice silenced (a stale build would add a line)
QUIET = {"PATH": "/usr/bin:/bin", "FORMATION_COMPILED_NOTICE": "1"}


@pytest.fixture
def fake_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A checkout with one source, and a "build" of it (a .py standing in for the .so: the
    finder loads whatever file the manifest names)."""
    root, build = tmp_path / "src", tmp_path / "build"
    for base, marker in ((root, "source"), (build, "build")):
        (base / "fakehot_pkg").mkdir(parents=True)
        (base / "fakehot_pkg" / "__init__.py").write_text("")
        (base / "fakehot_pkg" / "hot.py").write_text(f"WHO = {marker!r}\n")
    manifest = {
        "python": sys.implementation.cache_tag,
        "modules": {FAKE: {"file": "fakehot_pkg/hot.py",
                           "sha256": compiled.digest(root / "fakehot_pkg" / "hot.py"),
                           "stamp": compiled.stamp(root / "fakehot_pkg" / "hot.py")}},
        "support": {},
    }  # fmt: skip
    (build / compiled.MANIFEST).write_text(json.dumps(manifest))
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setattr(compiled, "HOT_MODULES", (FAKE,))  # the list the build was made of
    # this process's own build, if the venv has one, is set aside: the test has its own
    others = [f for f in sys.meta_path if type(f).__name__ != "_CompiledFinder"]
    monkeypatch.setattr(sys, "meta_path", others)
    monkeypatch.delitem(sys.modules, compiled.HOOK_MODULE, raising=False)
    yield root, build
    for name in (FAKE, "fakehot_pkg"):
        sys.modules.pop(name, None)


def test_a_fresh_build_is_loaded_instead_of_the_source(fake_build) -> None:
    root, build = fake_build
    assert compiled.activate(build, root, env={}) == "compiled (mypyc, 1 modules)"
    assert compiled.status() == "compiled (mypyc, 1 modules)"
    assert importlib.import_module(FAKE).WHO == "build"


def test_one_changed_source_turns_the_build_off_and_says_which(fake_build) -> None:
    root, build = fake_build
    (root / "fakehot_pkg" / "hot.py").write_text("WHO = 'edited source'\n")
    text = compiled.activate(build, root, env={})
    assert text.startswith("python (the compiled build is stale: fakehot_pkg/hot.py changed")
    assert importlib.import_module(FAKE).WHO == "edited source"


def test_a_source_touched_but_not_changed_keeps_the_build(fake_build) -> None:
    root, build = fake_build
    src = root / "fakehot_pkg" / "hot.py"
    os.utime(src, ns=(1, 1))  # a checkout's new time, the same bytes: the SHA-256 decides
    assert compiled.activate(build, root, env={}).startswith("compiled")


def test_the_environment_turns_a_fresh_build_off(fake_build) -> None:
    root, build = fake_build
    assert (
        compiled.activate(build, root, env={compiled.ENV: "0"}) == "python (FORMATION_COMPILED=0)"
    )
    assert importlib.import_module(FAKE).WHO == "source"


def test_a_build_for_another_python_or_with_a_file_missing_is_not_used(fake_build) -> None:
    root, build = fake_build
    manifest = json.loads((build / compiled.MANIFEST).read_text())
    (build / compiled.MANIFEST).write_text(json.dumps({**manifest, "python": "cpython-99"}))
    assert "for cpython-99" in compiled.activate(build, root, env={})
    (build / compiled.MANIFEST).write_text(json.dumps(manifest))
    (build / "fakehot_pkg" / "hot.py").unlink()
    assert "incomplete" in compiled.activate(build, root, env={})
    assert importlib.import_module(FAKE).WHO == "source"


def test_no_build_runs_the_sources(tmp_path) -> None:
    assert compiled.activate(tmp_path / "none", tmp_path, env={}) == "python (no compiled build)"


def test_every_hot_module_is_a_source_of_the_checkout() -> None:
    for m in compiled.HOT_MODULES:
        assert compiled.source_of(m).is_file(), m


@pytest.mark.long
@pytest.mark.skipif(shutil.which("cc") is None, reason="mypyc needs a C compiler")
def test_the_compiled_build_gives_the_same_run_bit_for_bit(tmp_path) -> None:
    """Build for real (about 90 s), then the same runs through the build and the sources."""
    out = tmp_path / "compiled"
    compiled.build(out=out)
    script = (
        "import sys; from formation import compiled; from pathlib import Path\n"
        "print(compiled.activate(Path(sys.argv[1])), file=sys.stderr)\n"
        "from formation.scenario import load; from formation.inprocess import run_inprocess\n"
        "from formation.summary import state_digest\n"
        "for m in ('l1', 'pid', 'lqr', 'dob'):\n"
        "    sc = load('paper', {'scenario.duration_s': 8.0, 'controller.motion': m,\n"
        "                        'faults.loss': 0.2})\n"
        "    print(state_digest(run_inprocess(sc, 3).final_states))\n"
    )
    runs = {}
    for which, switch in (("compiled", "1"), ("python", "0")):
        p = subprocess.run([sys.executable, "-c", script, str(out)], capture_output=True,
                           text=True, check=True, env={"PATH": "/usr/bin:/bin",
                                                       compiled.ENV: switch})  # fmt: skip
        assert p.stderr.strip().splitlines()[-1].startswith(which), p.stderr
        runs[which] = p.stdout.split()
    assert len(runs["python"]) == 4 and runs["compiled"] == runs["python"]


def test_the_hook_line_loads_this_file_and_does_nothing_for_a_checkout_that_is_gone(
    tmp_path,
) -> None:
    for module_file, expect in ((None, "formation_compiled_hook"), (tmp_path / "gone.py", "-")):
        line = compiled.hook_line(module_file).strip()
        code = f"{line}\nimport sys; print(sys.modules.get('formation_compiled_hook', '-'))"
        p = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True,
                           env={"PATH": "/usr/bin:/bin", compiled.ENV: "0"})  # fmt: skip
        assert p.returncode == 0 and p.stderr == "", p.stderr
        assert expect in p.stdout
    hook = compiled.install_hook(tmp_path)
    assert hook.name == compiled.HOOK_NAME and hook.read_text() == compiled.hook_line()


def test_a_build_is_due_without_one_after_an_edit_or_another_list_of_modules(
    fake_build, tmp_path, monkeypatch
) -> None:
    root, build = fake_build
    assert compiled.why_rebuild(tmp_path / "none", root) == "no compiled build yet"
    assert compiled.why_rebuild(build, root) is None
    monkeypatch.setattr(compiled, "HOT_MODULES", (FAKE, "fakehot_pkg.other"))
    assert (
        compiled.why_rebuild(build, root) == "the compiled build is of another list of hot modules"
    )
    # ... and the start-up hook does not load it either
    assert "another list of hot modules" in compiled.activate(build, root, env={})
    monkeypatch.setattr(compiled, "HOT_MODULES", (FAKE,))
    (root / "fakehot_pkg" / "hot.py").write_text("WHO = 'edited source'\n")
    assert compiled.why_rebuild(build, root) == (
        "the compiled build is stale: fakehot_pkg/hot.py changed"
    )


def test_the_hook_is_current_only_as_this_checkout_writes_it(tmp_path) -> None:
    assert not compiled.hook_is_current(tmp_path)
    compiled.install_hook(tmp_path)
    assert compiled.hook_is_current(tmp_path)
    (tmp_path / compiled.HOOK_NAME).write_text("import os\n")  # another checkout's, or edited
    assert not compiled.hook_is_current(tmp_path)


@pytest.mark.parametrize("text", ['{"modules": {"x": {"file": "x.so"', "[1, 2]", "{}",
                                  '{"modules": {"x": {"file": "x.so"}}}', '{"modules": {}, "support": []}'])  # fmt: skip
def test_a_build_with_an_unreadable_manifest_is_rebuilt_and_not_used(fake_build, text: str) -> None:
    root, build = fake_build
    (build / compiled.MANIFEST).write_text(text)  # cut short, or not a build's
    assert compiled.why_rebuild(build, root).startswith("the compiled build is not usable: ")
    assert compiled.activate(build, root, env={}).startswith(
        "python (the compiled build is not usable: "
    )
    assert importlib.import_module(FAKE).WHO == "source"


def test_a_machine_without_a_c_compiler_is_told_so_not_failed(tmp_path) -> None:
    assert compiled.compiler_problem({"CC": str(tmp_path / "no-such-cc")}) == (
        f"no C compiler ({tmp_path / 'no-such-cc'} not found)"
    )
    assert compiled.compiler_problem({"CC": "  "}) != "no C compiler (  not found)"  # Python's
    if shutil.which("cc") is not None:  # (the headers or mypyc may still be missing)
        assert not (compiled.compiler_problem({"CC": "cc -O2"}) or "").startswith("no C compiler")


def test_if_needed_runs_the_sources_when_the_machine_cannot_build(tmp_path) -> None:
    """``dev.py demo``'s build step on a machine without a compiler: one line, exit 0."""
    code = ("import sys; from formation import compiled; "
            "compiled.why_rebuild = lambda: 'no compiled build yet'; "
            "sys.exit(compiled.main(['--if-needed']))")  # fmt: skip
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=compiled.ROOT, env={**QUIET, "CC": str(tmp_path / "no-cc")})  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == [
        f"formation: no C compiler ({tmp_path / 'no-cc'} not found): the sources run, "
        "2-3x slower in process (docs/speed.md)"
    ]


@pytest.mark.parametrize(("error", "line"), [
    ("compiled.CompiledBuildError('mypyc failed: x.py:1: error: no')",
     "formation: no compiled build: mypyc failed: x.py:1: error: no; the sources run"),
    ("PermissionError('build/compiled')",
     "formation: no compiled build (PermissionError: build/compiled); the sources run"),
])  # fmt: skip
def test_if_needed_never_fails_the_install_a_failed_build_is_one_line(error, line) -> None:
    code = ("import sys; from formation import compiled\n"
            "compiled.why_rebuild = lambda: 'no compiled build yet'\n"
            "compiled.compiler_problem = lambda: None\n"
            f"def fail(): raise {error}\n"
            "compiled.build = fail\n"
            "sys.exit(compiled.main(['--if-needed']))\n")  # fmt: skip
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=compiled.ROOT, env=QUIET)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == [line]


def test_a_tool_that_patches_a_hot_class_starts_again_on_the_sources() -> None:
    """``run_sources_instead`` re-runs the same command with the build off, in one line."""
    code = ("import os, sys; from formation import compiled\n"
            "if os.environ.get(compiled.ENV) != '0': compiled.status = lambda: 'compiled (x)'\n"
            "compiled.run_sources_instead('wraps a method')\n"
            "print(os.environ[compiled.ENV], sys.argv[1:])\n")  # fmt: skip
    p = subprocess.run([sys.executable, "-c", code, "--flag"], capture_output=True, text=True,
                       cwd=compiled.ROOT, env=QUIET)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stderr.splitlines() == [
        "formation: wraps a method: running the sources (FORMATION_COMPILED=0)"
    ]
    assert p.stdout.strip() == "0 ['--flag']"


def test_a_touched_source_with_the_compiled_bytes_gets_its_stamp_back(fake_build) -> None:
    root, build = fake_build
    src = root / "fakehot_pkg" / "hot.py"
    os.utime(src, ns=(7, 7))  # a checkout: the same bytes, a new time (hashed at start-up)
    assert compiled.refresh_stamps(build, root) == 1
    entry = compiled.read_manifest(build)["modules"][FAKE]
    assert entry["stamp"] == compiled.stamp(src)
    assert compiled.refresh_stamps(build, root) == 0
    src.write_text("WHO = 'edited'\n")  # other bytes: stale, and no stamp is taken for it
    assert compiled.refresh_stamps(build, root) == 0
    assert compiled.stale_sources(compiled.read_manifest(build), root) == [FAKE]


def test_the_status_says_sources_when_the_hot_modules_came_from_other_sources(monkeypatch):
    """A worktree or PYTHONPATH ahead of the build: the finder steps aside, and the status
    must not claim the build (it did: a summary said "compiled" for a run of the sources)."""
    import types

    hook = types.SimpleNamespace(_state={"status": "compiled (mypyc, 1 modules)"})
    source = types.ModuleType("fakehot_pkg.hot")
    source.__file__ = "/elsewhere/fakehot_pkg/hot.py"
    monkeypatch.setattr(compiled, "HOT_MODULES", (FAKE,))
    monkeypatch.setitem(sys.modules, compiled.HOOK_MODULE, hook)
    monkeypatch.setitem(sys.modules, FAKE, source)
    assert compiled.status() == (
        "python (the sources of /elsewhere come first on sys.path, not the build's)"
    )
    source.__file__ = "/build/fakehot_pkg/hot" + importlib.machinery.EXTENSION_SUFFIXES[0]
    assert compiled.status() == "compiled (mypyc, 1 modules)"


def test_a_build_no_hook_activates_is_named_not_denied(monkeypatch) -> None:
    monkeypatch.delitem(sys.modules, compiled.HOOK_MODULE, raising=False)
    monkeypatch.setitem(compiled._state, "status", "python (no compiled build)")
    monkeypatch.setattr(compiled, "read_manifest", lambda: {"modules": {}})
    assert compiled.status().startswith("python (the compiled build is not hooked")
    monkeypatch.setattr(compiled, "read_manifest", lambda: None)
    assert compiled.status() == "python (no compiled build)"


@pytest.mark.parametrize("hot", [False, True])
def test_a_stale_builds_notice_waits_for_a_hot_module(hot: bool) -> None:
    """pip, ruff or a script of the venv that imports no hot module says nothing."""
    code = ("import os; from formation import compiled\n"
            "compiled._notice('python (the compiled build is stale: x)', os.environ)\n"
            "import json\n" + ("import agents.estimate\nimport agents.l1\n" if hot else ""))  # fmt: skip
    env = {"PATH": "/usr/bin:/bin", "FORMATION_COMPILED": "0"}  # the venv's own build quiet
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=compiled.ROOT, env=env)  # fmt: skip
    assert p.returncode == 0, p.stderr
    expect = ["formation: running the sources: the compiled build is stale: x"] if hot else []
    assert p.stderr.splitlines() == expect


def test_a_tool_can_name_the_command_it_starts_again() -> None:
    """``argv``: a tool's own command, not this process's (a main(argv) called from code)."""
    again = "import os, sys; print(os.environ['FORMATION_COMPILED'], sys.argv[1:])"
    code = ("import sys; from formation import compiled\n"
            "compiled.status = lambda: 'compiled (x)'\n"
            f"compiled.run_sources_instead('wraps', [sys.executable, '-c', {again!r}, '--given'])\n"
            "print('not replaced')\n")  # fmt: skip
    p = subprocess.run([sys.executable, "-c", code, "--mine"], capture_output=True, text=True,
                       cwd=compiled.ROOT, env=QUIET)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "0 ['--given']"
