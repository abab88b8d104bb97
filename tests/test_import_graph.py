"""The package structure: ``harness`` and ``moms`` import each other in no cycle, and nothing hides one.

The graph is built from the source (ast), not by importing, so that a cycle held
together by a function-local import is seen too. ``from a.b import c`` counts as an
edge to ``a.b.c`` when that is a module, else to ``a.b``; a package's ``__init__``
is an ancestor of its modules only through the import system, not an edge.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("harness", "moms")
#: A function-local import must say why in a comment starting with this (start-up time, optional module).
LAZY_MARK = "# lazy:"


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


def edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    graph[name].add(t)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (c := visit(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_graph_is_built_from_the_source():
    """The checker sees real edges (a broken parser would make the acyclicity test vacuous)."""
    g = edges(modules())
    assert "harness.stages.identify" in g["harness.run"]
    assert "moms.lqg" in g["harness.stages.control"]
    assert "harness.io.mcap_reader" in g["harness.io.view"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_import_graph_is_acyclic():
    cycle = find_cycle(edges(modules()))
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_moms_never_imports_harness():
    g = edges(modules())
    bad = {m: sorted(t for t in ts if t.startswith("harness")) for m, ts in g.items() if m.startswith("moms")}
    assert not any(bad.values()), bad


def test_no_function_local_import_without_a_reason():
    """Imports live at module top; a lazy one (start-up time, optional module) says why on its line."""
    offenders = []
    for name, path in modules().items():
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                for sub in ast.walk(node):
                    if isinstance(sub, ast.Import | ast.ImportFrom) and LAZY_MARK not in lines[sub.lineno - 1]:
                        offenders.append(f"{path.relative_to(ROOT)}:{sub.lineno}")
    assert not offenders, f"function-local imports without '{LAZY_MARK} <reason>': {offenders}"



def rooms(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The module graph of ``harness`` collapsed to its rooms (``harness.io.view`` -> ``io``)."""
    def room(m: str) -> str | None:
        parts = m.split(".")
        return (parts[1] if len(parts) > 1 else "harness") if parts[0] == "harness" else None

    out: dict[str, set[str]] = {}
    for m, ts in graph.items():
        if (r := room(m)) is None:
            continue
        out.setdefault(r, set()).update(t for t in map(room, ts) if t is not None and t != r)
    return out


#: The longest a module of ``harness`` may be, lines (issue 20: one subject a module).
MAX_MODULE_LINES = 800
#: The longest a function may be, lines; the closed-loop tick loop is the one exception (one flat
#: loop read top to bottom is clearer there than helpers called 1,000 times a second).
MAX_FUNCTION_LINES = 80
LONG_FUNCTIONS_ALLOWED = {("harness.sim.closed_loop", "simulate")}


def test_rooms_of_harness_form_no_cycle():
    """Sub-packages and top-level modules as nodes: no cycle (e.g. config <-> sim, io <-> report)."""
    g = rooms(edges(modules()))
    assert "sim" in g["config"] and "io" in g["report"]   # the collapse sees real edges
    assert find_cycle(rooms({"harness.a.x": {"harness.b.y"}, "harness.b.y": {"harness.a.z"},
                             "harness.a.z": set()})) == ["a", "b", "a"]
    cycle = find_cycle(g)
    assert cycle is None, "room cycle: " + " -> ".join(cycle)


def test_stages_never_import_report():
    """Stages compute; ``report/`` formats what they computed."""
    g = rooms(edges(modules()))
    assert "report" not in g["stages"], sorted(g["stages"])


def test_modules_and_functions_are_short():
    too_long = []
    for name, path in modules().items():
        if not name.startswith("harness"):
            continue
        text = path.read_text()
        if (n := text.count("\n")) > MAX_MODULE_LINES:
            too_long.append(f"{name}: {n} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and (name, node.name) not in LONG_FUNCTIONS_ALLOWED:
                if (n := node.end_lineno - node.lineno + 1) > MAX_FUNCTION_LINES:
                    too_long.append(f"{name}.{node.name}: {n} lines")
    assert not too_long, too_long
