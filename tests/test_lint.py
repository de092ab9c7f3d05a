"""The linter as part of the suite: `ruff check` (rules in pyproject.toml, [tool.ruff]) over the code
and its tests finds nothing. CI runs only scripts/test, so this test is where the lint runs."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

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
