"""The layout's rules, read from the source itself: no import cycle among the project's
modules, no private name used outside its module, imports only down the layers
(planner < vehicle < twin < flight), and a real drone's link that never loads the simulator.

Imports inside functions count: hiding a cycle in a function is still a cycle. Imports under
`if TYPE_CHECKING:` do not (they never run).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "vehicle", "twin", "flight")
SCRIPTS = ("tests", "benchmarks", "examples", "docs")
# Public despite the underscore: the standard library's documented os._exit.
# os._exit: the documented exit without clean-up; the pool's manager thread: joined on
# cancel against a CPython 3.11 exit race (flight/experiments/executors.py).
PRIVATE_ALLOWED = {("os", "_exit"), ("pool", "_executor_manager_thread")}
LAYERS = {"planner": set(), "vehicle": {"planner"}, "twin": {"planner", "vehicle"},
          "flight": {"planner", "vehicle", "twin"}}
# Within flight: who may import whom (links are the bottom; cli the top).
# config, limits, exits, lifeline, reaper, interrupt and environment are the base layer:
# they import no other part of flight but each other, and every part may use them (BASE is
# added to each below).
BASE = {"config", "limits", "exits", "lifeline", "reaper", "interrupt", "environment"}
FLIGHT_LAYERS = {name: deps | BASE for name, deps in {
    "config": set(),
    "limits": set(),
    "lifeline": set(),
    "reaper": set(),
    "interrupt": set(),
    "environment": set(),
    "exits": set(),
    "links": {"links"},
    "output": {"output"},
    "mission": {"mission", "links", "output"},
    "experiments": {"experiments", "mission", "links", "output"},
    "commands": {"commands", "experiments", "mission", "links", "output"},
    "cli": {"commands", "experiments", "mission", "links", "output"},
}.items()}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_files(roots=PACKAGES) -> list[Path]:
    return sorted(p for r in roots for p in (ROOT / r).rglob("*.py"))


MODULES = {module_name(p): p for p in project_files()}


def _type_checking_lines(tree: ast.AST) -> set[int]:
    """Line numbers of imports under `if TYPE_CHECKING:` (never executed)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for inner in ast.walk(sub):
                    lines.add(getattr(inner, "lineno", -1))
    return lines


def imports(path: Path) -> list[tuple[str, str | None, int]]:
    """(module, imported name or None, line) of every import that runs, anywhere in the
    file (functions included)."""
    tree = ast.parse(path.read_text(), str(path))
    skip = _type_checking_lines(tree)
    out = []
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            out += [(alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out += [(node.module, alias.name, node.lineno) for alias in node.names]
    return out


def project_edges() -> dict[str, set[str]]:
    """module -> the project modules it imports (`from a.b import c` is a.b.c when that is
    a module, else a.b)."""
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        for target, name, _ in imports(path):
            full = f"{target}.{name}" if name else target
            dep = full if full in MODULES else target
            if dep in MODULES and dep != mod:
                graph[mod].add(dep)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph)))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    # The finder itself, on a graph with a known cycle (b -> c -> d -> b) and a tail.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"d"}, "d": {"b"}, "e": set()}
    assert cycles(graph) == [["b", "c", "d"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_projects_modules():
    assert len(MODULES) > 60  # the walk really found the packages
    assert cycles(project_edges()) == []


def _defined_privates(tree: ast.AST) -> set[str]:
    """Private names a module defines: functions, classes, names it assigns, attributes it
    sets on self or cls (its classes' own), dataclass fields, object.__setattr__ names.
    Setting `other._x` does not define `_x`: that is reaching into another's state."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            if ast.unparse(node.value) in ("self", "cls"):
                names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, ast.Call) and ast.unparse(node.func).endswith("__setattr__"):
            if len(node.args) >= 2 and isinstance(node.args[1], ast.Constant):
                names.add(str(node.args[1].value))
    return {n for n in names if n.startswith("_") and not n.startswith("__")}


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_imports(paths: list[Path]) -> list[str]:
    """`from mod import _name` / `import mod._name` of a project module's private name."""
    ours = PACKAGES + ("tests",)
    bad = []
    for path in paths:
        for target, name, line in imports(path):
            if target.split(".")[0] not in ours:
                continue
            parts = target.split(".") + ([name] if name else [])
            if any(_private(p) for p in parts):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {target} {name or ''}".strip())
    return bad


def private_attributes(paths: list[Path]) -> list[str]:
    """`thing._name` where thing is not self or cls and this module defines no `_name`: a
    private of another module reached into (an object's or a module's)."""
    bad = []
    for path in paths:
        tree = ast.parse(path.read_text(), str(path))
        own = _defined_privates(tree)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id in ("getattr", "setattr", "hasattr")
                    and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
                    and isinstance(node.args[1].value, str) and _private(node.args[1].value)
                    and ast.unparse(node.args[0]) not in ("self", "cls")
                    and node.args[1].value not in own):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
                continue
            if not (isinstance(node, ast.Attribute) and _private(node.attr)):
                continue
            base = ast.unparse(node.value)
            if base in ("self", "cls") or node.attr in own:
                continue
            if (base, node.attr) in PRIVATE_ALLOWED:
                continue
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    return bad


def test_the_private_checks_catch_what_they_look_for(tmp_path):
    # Both checks, on a file that does each wrong thing once.
    src = tmp_path / "sample.py"
    src.write_text("from planner.gp import _secret\nimport flight.config\n"
                   "def f(sim):\n    sim._steady = 1\n    return flight.config._hidden\n"
                   "def g(pool):\n    return getattr(pool, '_broken', False)\n")
    paths = [src]
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        assert private_imports(paths) == ["sample.py:1: planner.gp _secret"]
        # Writing another object's private (twin/faults.py once set Sim._steady) and reading
        # a module's.
        assert private_attributes(paths) == [
            "sample.py:4: sim._steady", "sample.py:5: flight.config._hidden",
            "sample.py:7: getattr(pool, '_broken', False)"]
    finally:
        ROOT = saved


def test_no_private_name_is_imported_from_another_module():
    files = project_files(PACKAGES + SCRIPTS)
    assert private_imports(files) == []


def test_no_module_reaches_into_another_modules_privates():
    assert private_attributes(project_files()) == []


def _layer_violations() -> list[str]:
    bad = []
    for mod, deps in project_edges().items():
        top = mod.split(".")[0]
        for dep in deps:
            dep_top = dep.split(".")[0]
            if dep_top != top and dep_top not in LAYERS[top]:
                bad.append(f"{mod} -> {dep}")
            if top == dep_top == "flight" and mod != "flight" and dep != "flight":
                mine, theirs = mod.split(".")[1], dep.split(".")[1]
                if mine != theirs and theirs not in FLIGHT_LAYERS[mine]:
                    bad.append(f"{mod} -> {dep}")
    return sorted(bad)


def test_imports_only_go_down_the_layers():
    assert _layer_violations() == []


@pytest.mark.parametrize("package", ["planner", "vehicle", "flight"])
def test_only_the_twin_imports_mujoco(package):
    users = [f"{p.relative_to(ROOT)}:{line}" for p in project_files((package,))
             for target, _, line in imports(p) if target.split(".")[0] == "mujoco"]
    assert users == []


def test_flying_a_real_drone_loads_neither_the_twin_nor_mujoco():
    # A real import, in a fresh interpreter: the MAVLink link and everything it pulls in.
    code = ("import sys, flight.links.mavlink.link, flight.links.mavlink.worker\n"
            "print(sorted(m for m in sys.modules if m == 'mujoco' or m.startswith('twin')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, check=True)
    assert done.stdout.strip() == "[]"
