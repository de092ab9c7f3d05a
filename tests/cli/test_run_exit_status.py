"""``scenecomplete run`` on a good frame, as a user runs it (a subprocess), exits 0: the whole
pipeline, the simulate stage's native libraries included, leaves the process's heap intact to
its exit (a corrupted heap aborts the interpreter after the scene is written, with status 134)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.support.hostile import write_frame
from tests.support.realdata import require_realdata


def _run(frame: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "scenecomplete.cli", "run", str(frame), "--out", str(out), "--workers", "1"],
        capture_output=True, text=True, timeout=600,
    )


def test_a_generated_tabletop_frame_runs_and_exits_zero(tmp_path):
    frame = write_frame(tmp_path / "frame")
    result = _run(frame, tmp_path / "out")
    assert result.returncode == 0, result.stderr[-2000:]
    assert list((tmp_path / "out" / "scenes").glob("*/v/*/scene.glb"))


def test_a_real_frame_runs_and_exits_zero(tmp_path):
    result = _run(require_realdata() / "6dofgn_mustard", tmp_path / "out")
    assert result.returncode == 0, result.stderr[-2000:]
    assert list((tmp_path / "out" / "scenes").glob("*/v/*/scene.glb"))
