"""The import graph keeps its floors: ``common`` below the services, each service package on
its own, composition roots on top, and no cycles anywhere."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "services", "bench")
SERVICES = ("actor", "replay", "learner", "viewer", "report")
# modules that compose several services (commands, the local trainer, the evaluator)
ROOTS = ("services.cli", "services.local", "services.evaluate", "services.up")
# what one service may take from another: the viewer draws the arena from the actor's layout
ALLOWED = {("services.viewer", "services.actor.scene")}


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[str]]:
    """Every project module and the project modules it imports (at any depth of its code)."""
    graph: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            found = set()
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
                elif isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                else:
                    continue
                found |= {n for n in names if n.split(".")[0] in PACKAGES}
            graph[_module(path)] = found
    modules = set(graph)
    return {m: {t for t in targets if t in modules and t != m} for m, targets in graph.items()}


def _service(module: str) -> str | None:
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 and parts[1] in SERVICES else None


def _is_root(module: str) -> bool:
    return module in ROOTS or module.endswith(".command") or module.endswith("_command")


def test_common_imports_neither_services_nor_benches() -> None:
    bad = [(m, t) for m, ts in imports().items() if m.startswith("common") for t in ts]
    assert [(m, t) for m, t in bad if not t.startswith("common")] == []


def test_only_benches_import_benches() -> None:
    graph = imports()
    bad = [(m, t) for m, ts in graph.items() if not m.startswith("bench") for t in ts]
    bad = [(m, t) for m, t in bad if t.startswith("bench") and not _is_root(m)]
    assert bad == []


def test_services_do_not_reach_into_each_other() -> None:
    bad = []
    for module, targets in imports().items():
        own = _service(module)
        if own is None or _is_root(module):
            continue
        for target in targets:
            other = _service(target)
            if other not in (None, own) and (own, target) not in ALLOWED:
                bad.append((module, target))
    assert bad == []


def test_there_are_no_import_cycles() -> None:
    graph = imports()
    state: dict[str, int] = {}  # 1: on the path, 2: done
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == []
