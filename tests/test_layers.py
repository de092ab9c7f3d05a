"""The library's dependency graph: no arrow up a layer, no import circle.

Imports inside functions count too: hiding an upward import in a function body is how a
circle used to pass unnoticed (benchmark.report and benchmark.run).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "scenecomplete"

LAYERS = {
    "errors": 0, "validation": 0,
    "model": 1,
    "geometry": 2, "storage": 2,
    "stages": 3,
    "datasets": 4, "evaluation": 4, "simulation": 4,
    "backends": 5,
    "pipeline": 6,
    "benchmark": 7,
    "training": 8,
    "cli": 9,
}  # fmt: skip
"""Each top-level part of ``scenecomplete`` and its layer: a module may import its own layer and below."""


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("scenecomplete", *path.relative_to(PACKAGE).with_suffix("").parts)
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


def _imports(path: Path, modules: dict[str, Path]) -> list[tuple[int, str]]:
    """``(line, module)`` of every import of a ``scenecomplete`` module, at any depth of the file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("scenecomplete"):
            for alias in node.names:
                child = f"{node.module}.{alias.name}"  # "from package import module" names the module
                found.append((node.lineno, child if child in modules else node.module))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names if alias.name.startswith("scenecomplete")]
    return found


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_every_part_of_the_library_has_a_layer():
    parts = {path.relative_to(PACKAGE).parts[0].removesuffix(".py") for path in PACKAGE.rglob("*.py")}
    assert parts - {"__init__"} == set(LAYERS)


def test_no_import_points_up_a_layer():
    modules = _modules()
    upward = []
    for name, path in modules.items():
        own = _layer(name)
        for line, imported in _imports(path, modules):
            other = _layer(imported)
            if own is not None and other is not None and other > own:
                upward.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {imported}")
    assert not upward, "\n".join(upward)


def test_backends_do_not_import_each_other():
    modules = _modules()
    crossing = []
    for name, path in modules.items():
        parts = name.split(".")
        if parts[1:2] != ["backends"] or len(parts) < 3:
            continue
        for line, imported in _imports(path, modules):
            other = imported.split(".")
            if other[1:2] == ["backends"] and len(other) > 2 and other[2] != parts[2]:
                crossing.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {imported}")
    assert not crossing, "\n".join(crossing)


def test_no_import_circle():
    modules = _modules()
    graph = {name: {m for _, m in _imports(path, modules) if m in modules and m != name} for name, path in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph[node]:
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for node in graph:
        if node not in index:
            visit(node)
    assert not circles, circles
