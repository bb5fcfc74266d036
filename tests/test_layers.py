"""The house's import structure, read from the source (no import executed): which folder may import which, no
import circles between modules (counting imports inside functions too), and nothing imports the command line."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("inputs", "adapters", "vision", "sim_adapters", "cell")
# folder -> the folders of ours it may import (README, "Architecture": dependencies point one way)
MAY_IMPORT = {
    "inputs": set(),
    "adapters": set(),
    "vision": {"inputs"},
    "sim_adapters": {"inputs", "adapters", "vision"},
    "cell": {"inputs", "adapters", "vision", "sim_adapters"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for folder in FOLDERS:
        for py in (REPO / folder).rglob("*.py"):
            parts = list(py.relative_to(REPO).with_suffix("").parts)
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = py
    return out


@functools.cache
def _graph() -> dict[str, set[str]]:
    """module -> the modules of ours it imports, anywhere in its text (``from p import m`` counts as ``p.m``
    when m is a module, else as ``p``)."""
    mods = _modules()

    def ours(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, py in mods.items():
        package = mod if py.name == "__init__.py" else mod.rpartition(".")[0]
        names = []
        for node in ast.walk(ast.parse(py.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names += [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                names += [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
        graph[mod] = {t for t in map(ours, names) if t and t != mod}
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_each_folder_imports_only_the_floors_below_it():
    graph = _graph()
    upward = [
        (mod, dep)
        for mod, deps in sorted(graph.items())
        for dep in sorted(deps)
        if dep.split(".")[0] != mod.split(".")[0] and dep.split(".")[0] not in MAY_IMPORT[mod.split(".")[0]]
    ]
    assert upward == []


def test_no_import_circles_in_the_tree():
    graph = _graph()
    assert len(graph) > 150 and sum(map(len, graph.values())) > 500  # the walk saw the house
    assert _circles(graph) == []


def test_the_circle_finder_finds_one():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_nothing_imports_the_command_line_and_the_core_no_other_wing():
    graph = _graph()
    into_cli = [m for m, deps in graph.items() if any(d.startswith("cell.cli") for d in deps)]
    assert [m for m in into_cli if not m.startswith("cell.cli")] == ["cell.__main__"]
    wings = {p.name for p in (REPO / "cell").iterdir() if (p / "__init__.py").exists()} - {"core"}
    core_out = {d for m, deps in graph.items() if m.startswith("cell.core") for d in deps}
    assert {d for d in core_out if d.split(".")[:2][-1] in wings} == set()
