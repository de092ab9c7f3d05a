"""``scenecomplete run`` on hostile frames, as a user runs it (a subprocess): it exits non-zero,
each bad frame gets one stderr line that names its file and the problem, and nothing prints a
traceback. The frames come from tests/support/hostile.py."""

from __future__ import annotations

import os
import re
import subprocess
import sys

from tests.support.hostile import CASES, build_case

# Cheap to read, and between them a header bomb, a FIFO, a device, the wrong depth units, an
# implausible camera, an empty file and console markup.
CHOSEN = ("rgb_30000x30000", "depth_is_a_fifo", "depth_is_dev_zero", "depth_all_65535", "fx_0.001",
          "depth_empty", "cam_K_with_markup")
PROGRESS = re.compile(r"━|\d+%\s+(-:--:--|\d+:\d\d:\d\d)")


def run_cli(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "scenecomplete.cli", "run", *args, "--workers", "1"],
        capture_output=True, text=True, timeout=120, cwd=cwd, env={**os.environ, "COLUMNS": "200"},
    )


def stderr_lines(result: subprocess.CompletedProcess) -> list[str]:
    text = result.stderr.replace("\r", "\n")
    return [line for line in text.splitlines() if line.strip() and not PROGRESS.search(line)]


def test_a_dataset_of_hostile_frames_fails_each_with_one_line_naming_its_file(tmp_path):
    root = tmp_path / "hostile"
    folders = {name: build_case(root, name) for name in CHOSEN}
    result = run_cli(str(root), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode != 0
    assert "Traceback" not in result.stderr + result.stdout
    lines = stderr_lines(result)
    for name, folder in folders.items():
        path = str(folder / CASES[name][1])
        naming = [line for line in lines if path in line]
        assert len(naming) == 1, (name, lines)
        assert naming[0].split(path, 1)[1].lstrip(": ").strip(), naming[0]  # the problem follows the file


def test_one_frame_folder_whose_depth_is_a_fifo_exits_at_once(tmp_path):
    folder = build_case(tmp_path, "depth_is_a_fifo")
    result = run_cli(str(folder), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    (line,) = [line for line in stderr_lines(result) if str(folder / "depth.png") in line]
    assert "FIFO" in line
