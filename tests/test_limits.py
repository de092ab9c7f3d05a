"""Size limits (STYLE.md: one concept per module, small functions): no module over 600 lines and
no function over 80 in scenecomplete/, flows/ and tasks/.

The allowlists hold what is still over, each at its present length: a listed entry fails when it
grows, and when it comes within the limit (then it leaves the list), so the lists only shrink.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["scenecomplete", "flows", "tasks"]
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80

# Module path -> its present length.
MODULES_OVER: dict[str, int] = {
}

# "path::function" -> its present length (a method is named by its function name alone).
FUNCTIONS_OVER: dict[str, int] = {
}


def _sources() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _measure() -> tuple[dict[str, int], dict[str, int]]:
    modules, functions = {}, {}
    for path in _sources():
        name = path.relative_to(ROOT).as_posix()
        text = path.read_text()
        modules[name] = len(text.splitlines())
        for node in ast.walk(ast.parse(text, filename=name)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert node.end_lineno is not None
                key = f"{name}::{node.name}"
                functions[key] = max(functions.get(key, 0), node.end_lineno - node.lineno + 1)
    return modules, functions


def _problems(measured: dict[str, int], allowed: dict[str, int], limit: int, what: str) -> list[str]:
    problems = []
    for name, length in sorted(measured.items()):
        if length > limit and name not in allowed:
            problems.append(f"{name}: {length} lines, over the {limit}-line limit for a {what}")
        elif name in allowed and length > allowed[name]:
            problems.append(f"{name}: grew to {length} lines (allowed while being split: {allowed[name]})")
    for name in sorted(allowed):
        if measured.get(name, 0) <= limit:
            problems.append(f"{name}: now within {limit} lines (or gone); remove it from the allowlist")
    return problems


def test_no_module_over_600_lines():
    modules, _ = _measure()
    problems = _problems(modules, MODULES_OVER, MAX_MODULE_LINES, "module")
    assert not problems, "\n".join(problems)


def test_no_function_over_80_lines():
    _, functions = _measure()
    problems = _problems(functions, FUNCTIONS_OVER, MAX_FUNCTION_LINES, "function")
    assert not problems, "\n".join(problems)


def test_the_limits_see_the_packages():
    # Guards against a test that passes because it measures nothing.
    modules, functions = _measure()
    assert len(modules) > 50 and len(functions) > 500
    assert "scenecomplete/pipeline/steps.py" in modules and "flows/dataset.py" in modules
