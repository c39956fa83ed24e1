"""The code stays a size a newcomer can read: no module over 600 lines (the config and the wire
contract, tables by nature, excepted), no function over 60, no import cycle among the project's
modules, no test that reaches into a service object's private fields (rules are tested
through their machines' public methods, services through their messages), and a reader who
follows the config from the actor's entry goes down through its parts, returning to a module
already left at most twice."""

from __future__ import annotations

import ast
import dataclasses
import re
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "services", "bench")
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 60
TABLES = {"common/config.py", "common/wire.py"}
# a service object in a test: an ActorNode, LearnerNode, ReplayNode or ViewerNode, by the names
# the tests give them
SERVICE_PRIVATE = re.compile(r"\b(node|actor|learner|replay|viewer)\._[a-z]\w*")
MAX_RETURNS = 2  # to one module, in the config's walk from a node's entry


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


def returns(walk: Sequence[str]) -> dict[str, int]:
    """How often each module of ``walk`` is entered again after it was left (consecutive
    repeats are one stay): the modules a reader of the code goes back to."""
    stays = [m for k, m in enumerate(walk) if k == 0 or walk[k - 1] != m]
    return {m: n - 1 for m, n in Counter(stays).items() if n > 1}


def test_returns_count_each_module_entered_again() -> None:
    walk = ["node", "node", "rollout", "model", "rollout", "rollout", "precision", "rollout"]
    assert returns(walk) == {"rollout": 2}
    assert returns(["node", "service", "node", "env", "node"]) == {"node": 2}
    assert returns(["node", "node", "env"]) == {}
    assert returns([]) == {}


def config_walk(build: Callable[[], object], config: Any) -> list[str]:
    """The project modules whose functions are called, while ``build()`` runs, with ``config``
    or one of its sections (by identity) as an argument, in call order."""
    held = {id(config)} | {
        id(v)
        for f in dataclasses.fields(config)
        if dataclasses.is_dataclass(v := getattr(config, f.name))
    }
    walk: list[str] = []

    def profile(frame: FrameType, event: str, arg: object) -> None:
        module = frame.f_globals.get("__name__", "")
        if event != "call" or module.split(".")[0] not in PACKAGES:
            return
        code, values = frame.f_code, frame.f_locals
        names = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
        if any(id(values.get(name)) in held for name in names):
            walk.append(module)

    previous = sys.getprofile()
    sys.setprofile(profile)
    try:
        build()
    finally:
        sys.setprofile(previous)
    return walk


def test_the_config_goes_down_through_the_actors_parts() -> None:
    """From ``ActorNode(config, ...)``, the config's walk enters no module again more than
    :data:`MAX_RETURNS` times: the node hands each part what it needs, once."""
    from common import config as cfgmod
    from services.actor.node import ActorNode

    config = cfgmod.load("smoke", None, ["actor.overlap=off", "actor.compile=off"])
    nodes: list[ActorNode] = []
    walk = config_walk(lambda: nodes.append(ActorNode(config, 0)), config)
    for node in nodes:
        node.close()
    assert walk[:2] == ["services.actor.node", "common.service"], walk
    assert all(n <= MAX_RETURNS for n in returns(walk).values()), walk
