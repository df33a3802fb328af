"""The module map holds: no import cycle, a robot's brain without the world, no giant modules.

The import graph of the project's packages is built from their source with
:mod:`ast` (nothing is imported): every ``import`` and ``from ... import``,
at module level or inside a function, counts, so a lazy import cannot hide
a cycle. Rules:

* no cycle among the project's modules;
* ``agents/`` (a robot's brain) and ``model/`` (the nominal model both
  sides share) import neither the simulator (``plant``), nor the
  application (``formation``), nor the dashboards, nor the bus library
  (``zenoh``): the control math runs and tests without them;
* no module over :data:`MAX_LINES` lines unless its docstring says why
  (a sentence with "over 600 lines because").

A rule broken today by a file the dashboards do not own is listed in
:data:`KNOWN_OFFENDERS` with the reason, so this test still guards
everything else; its owner removes the entry with the fix (an entry that no
longer offends fails the test, so the list cannot go stale).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("formation", "agents", "plant", "bus", "dashboards", "model")
BRAIN = ("agents", "model")
FORBIDDEN_IN_BRAIN = ("plant", "formation", "dashboards", "zenoh")
MAX_LINES = 600
LONG_REASON = re.compile(r"over\s+600\s+lines\s+because", re.IGNORECASE)

# (rule, module or cycle) -> why it is accepted for now. Rules: "cycle", "brain", "long".
KNOWN_OFFENDERS: dict[tuple[str, str], str] = {}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imported_names(path: Path, name: str) -> set[str]:
    """Every module name ``path`` imports, anywhere in it (relative imports resolved)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                head = ".".join(base + ([node.module] if node.module else []))
            else:
                head = node.module or ""
            out.add(head)
            out.update(f"{head}.{alias.name}" for alias in node.names)  # maybe submodules
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (a name that is not a module: its package)."""
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for imported in imported_names(path, name):
            target = imported
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and target.split(".")[0] in PACKAGES:
                deps.add(target)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def offences() -> dict[tuple[str, str], str]:
    """Every broken rule: (rule, what) -> detail."""
    found: dict[tuple[str, str], str] = {}
    graph = import_graph()
    for comp in cycles(graph):
        found["cycle", " <-> ".join(comp)] = "these modules import each other"
    modules = project_modules()
    for name, path in modules.items():
        if name.split(".")[0] in BRAIN:
            top = {i.split(".")[0] for i in imported_names(path, name)}
            bad = sorted(top & set(FORBIDDEN_IN_BRAIN))
            if bad:
                found["brain", name] = f"imports {', '.join(bad)}"
        lines = len(path.read_text().splitlines())
        if lines > MAX_LINES:
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            if not LONG_REASON.search(doc):
                found["long", name] = f"{lines} lines, and its docstring does not say why"
    return found


def test_the_graph_sees_imports_everywhere_in_a_module(tmp_path) -> None:
    """The parser itself: function-level, relative and from-imports all count."""
    src = tmp_path / "m.py"
    src.write_text(
        "import a.b\nfrom c import d\nfrom . import sibling\n"
        "def f():\n    from .pkg.mod import g\n    import zenoh\n"
    )
    names = imported_names(src, "x.y.m")
    assert {"a.b", "c", "c.d", "x.y", "x.y.sibling", "x.y.pkg.mod", "zenoh"} <= names


def test_cycles_are_found() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [["a", "b", "c"]]


def test_no_import_cycle_no_world_in_the_brain_no_giant_module() -> None:
    found = offences()
    new = {k: v for k, v in found.items() if k not in KNOWN_OFFENDERS}
    assert not new, "\n".join(f"{rule}: {what}: {why}" for (rule, what), why in new.items())
    fixed = sorted(set(KNOWN_OFFENDERS) - set(found))
    assert not fixed, f"no longer offending, remove from KNOWN_OFFENDERS: {fixed}"


# Modules no other module imports, because they are run: ``python -m ...`` or the command.
ENTRY_POINTS = {
    "formation.cli": "the `formation` command (pyproject [project.scripts])",
    "formation.sweep.bench": "python -m formation.sweep.bench (the sweep's overhead)",
    "agents.pid_tuning": "python -m agents.pid_tuning (derives the PID, DOB and L1 defaults)",
}


def test_every_module_is_imported_or_run() -> None:
    """A module nothing imports and nobody runs is dead code (formation/links.py was:
    the in-process runner's old share inbox, kept alive only by its own docstring)."""
    graph = import_graph()
    imported = set().union(*graph.values())
    packages = {m for m in graph if (ROOT / m.replace(".", "/") / "__init__.py").exists()}
    orphans = sorted(set(graph) - imported - packages - set(ENTRY_POINTS))
    assert not orphans, f"imported by no module and not an entry point: {orphans}"
    assert set(ENTRY_POINTS) <= set(graph)  # an entry point that is gone leaves the list


def test_the_dashboards_form_no_cycle_with_the_application() -> None:
    """What issue 13 found: dashboards.recorder <-> commands <-> report, hidden by lazy imports."""
    graph = import_graph()
    dash = {m for m in graph if m.startswith("dashboards.")}
    assert not [c for c in cycles(graph) if dash & set(c)]
    assert "dashboards.recorder" not in graph["dashboards.report"]


SYS_PATH_EDIT = re.compile(r"sys\.path\.(insert|append|extend)\b|sys\.path\s*[+]?=")


def test_no_sys_path_edits() -> None:
    """The editable install and pytest's ``pythonpath`` find the code: a script or test that
    edits ``sys.path`` hides a packaging bug and imports a different tree than CI does."""
    folders = (*PACKAGES, "tests", "benchmarks")
    found = [
        f"{path.relative_to(ROOT)}:{i}"
        for folder in folders
        for path in sorted((ROOT / folder).rglob("*.py"))
        for i, line in enumerate(path.read_text().splitlines(), 1)
        if SYS_PATH_EDIT.search(line) and path.name != "test_architecture.py"
    ]
    assert not found, found
