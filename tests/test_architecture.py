"""The floors of docs/architecture.md: no module imports a floor above its own, and no import
cycle, counting the imports inside functions too (a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "idnrefine"

#: floor of each top-level part of the package (docs/architecture.md)
FLOORS = {
    "__init__": 0, "errors": 0, "options": 0, "records": 0, "geometry": 0, "tensors": 0, "resample": 0,
    "solver": 1, "confidence": 1, "io": 1,
    "mvs": 2, "refine": 2,
    "fusion": 3, "evaluation": 3, "parallel": 3,
    "pipeline": 4,
    "demo": 5,
    "cli": 6,
}
#: modules whose floor is not their part's: the demo's scene makers are data for tests and training
MODULE_FLOORS = {"idnrefine.demo.scene": 2, "idnrefine.demo.planes": 2, "idnrefine.demo": 2}
#: parts of one floor that must not import each other (io knows no solver, the solver no files)
APART = {("solver", "io"), ("io", "solver"), ("solver", "confidence"), ("io", "confidence"), ("confidence", "io"),
         ("confidence", "solver")}


def _module(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    mods = {_module(p): p for p in PKG.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for n in names:
                # "from idnrefine.solver import fast" inside the package imports a sibling, not a cycle
                if n in mods and n != m and not m.startswith(n + ".") and n.startswith("idnrefine"):
                    graph[m].add(n)
    return graph


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_no_module_imports_a_floor_above_its_own():
    bad = []
    for m, deps in _graph().items():
        for d in deps:
            a, b = _part(m), _part(d)
            if d == "idnrefine":  # the package's __init__ (version, IdnError): ground floor
                continue
            fa, fb = MODULE_FLOORS.get(m, FLOORS[a]), MODULE_FLOORS.get(d, FLOORS[b])
            if fb > fa or (a, b) in APART:
                bad.append(f"{m} -> {d}")
    assert not bad, bad


def test_no_import_cycles():
    graph = _graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if d == "idnrefine":
                continue
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d] if d in stack else [m, d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_only_the_cli_prints_or_uses_click():
    for p in PKG.rglob("*.py"):
        if p.name == "cli.py":
            continue
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                raise AssertionError(f"{p.relative_to(PKG)}:{node.lineno} prints")
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mod = node.module if isinstance(node, ast.ImportFrom) else node.names[0].name
                assert not (mod or "").startswith("click"), f"{p.relative_to(PKG)} imports click"
