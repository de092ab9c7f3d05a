"""The linter and the type checker as part of the suite: `ruff check` (rules in pyproject.toml,
[tool.ruff]) over the code and its tests, and `mypy` ([tool.mypy]) over the library, find nothing.
CI runs only scripts/test, so this test is where they run."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHECKED = ["scenecomplete", "tasks", "flows", "deployments", "scripts", "tests"]


def test_ruff_check_is_clean():
    # Fails rather than skips: scripts/setup.sh installs ruff (the dev extra, pinned in constraints.txt).
    assert importlib.util.find_spec("ruff") is not None, (
        f"ruff is not installed in {sys.prefix}; run scripts/setup.sh (it installs the pinned ruff)"
    )
    result = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", *CHECKED],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, f"ruff check found problems:\n{result.stdout}{result.stderr}"


# The library and the Prefect layer (flows/, tasks/, deployments/) alike.
TYPE_CHECKED = ["scenecomplete", "flows", "tasks", "deployments"]


@pytest.mark.timeout(1200)
def test_mypy_is_clean():
    # A cold run takes minutes on a busy machine; the cache (.mypy_cache, ignored by git) makes
    # later runs take seconds. Fails rather than skips without mypy, as ruff does.
    assert importlib.util.find_spec("mypy") is not None, (
        f"mypy is not installed in {sys.prefix}; run scripts/setup.sh (it installs the pinned mypy)"
    )
    result = subprocess.run(
        [sys.executable, "-m", "mypy", *TYPE_CHECKED],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1100,
    )
    assert result.returncode == 0, f"mypy found problems:\n{result.stdout}{result.stderr}"
