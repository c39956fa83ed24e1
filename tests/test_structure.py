"""The code stays a size a newcomer can read: no module over 600 lines (the config and the wire
contract, tables by nature, excepted), no function over 60, no import cycle among the project's
modules, and no test that reaches into a service object's private fields (rules are tested
through their machines' public methods, services through their messages)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "services", "bench")
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 60
TABLES = {"common/config.py", "common/wire.py"}
# a service object in a test: an ActorNode, LearnerNode, ReplayNode or ViewerNode, by the names
# the tests give them
SERVICE_PRIVATE = re.compile(r"\b(node|actor|learner|replay|viewer)\._[a-z]\w*")


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def test_no_module_is_too_long() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in modules().values()
        if (n := p.read_text().count("\n")) > MAX_MODULE_LINES
        and str(p.relative_to(ROOT)) not in TABLES
    }
    assert long == {}


def test_no_function_is_too_long() -> None:
    long = []
    for path in modules().values():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines})")
    assert long == []


def imports(path: Path, known: dict[str, Path]) -> set[str]:
    """The project's modules ``path`` imports (at any depth: a lazy import is one too)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                out.add(full if full in known else node.module)
        elif isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
    return {m for m in out if m in known}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_cycles_are_found_where_there_are_some() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle() -> None:
    known = modules()
    graph = {name: imports(path, known) - {name} for name, path in known.items()}
    assert cycles(graph) == []


def test_no_test_reaches_into_a_service_objects_private_fields() -> None:
    found = [
        f"{path.name}:{n}: {m.group(0)}"
        for path in sorted((ROOT / "tests").rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        for m in SERVICE_PRIVATE.finditer(line)
    ]
    assert found == []
