"""`scenecomplete doctor` and the preflight of `run` and `benchmark`: a machine without what the
profile needs fails at once, before any scene, with one message listing what is missing."""

from __future__ import annotations

import time

import pytest
from typer.testing import CliRunner

from scenecomplete.cli import app
from scenecomplete.pipeline.steps import stage_names
from tests.flows.conftest import write_upstream_scene
from tests.pipeline.simple_backends import box_frame

runner = CliRunner(env={"COLUMNS": "250"})


@pytest.fixture(autouse=True)
def _nothing_installed_here(tmp_path, monkeypatch):
    monkeypatch.setenv("SCENECOMPLETE_WEIGHTS_DIR", str(tmp_path / "no-weights"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "no-hf-cache"))
    monkeypatch.setenv("SCENECOMPLETE_VLM_BASE_URL", "http://vlm.invalid/v1")


def test_doctor_lists_every_stage_and_exits_1_when_something_is_missing():
    result = runner.invoke(app, ["doctor", "--profile", "foundation"])
    assert result.exit_code == 1, result.output
    rows = [line for line in result.output.splitlines() if line.startswith("│ ")]
    listed = [row.split("│")[1].strip() for row in rows if row.split("│")[1].strip()]
    assert listed == list(stage_names())
    assert "thing(s) missing; what to do:" in result.output
    assert "- scale.dinov2: DINOv2 (dinov2_dir): DINOv2 weights not found" in result.output
    assert "every checkpoint at once: scenecomplete models fetch --profile foundation --dir DIR" in result.output


def test_doctor_passes_on_the_classical_profile():
    result = runner.invoke(app, ["doctor"])
    assert result.exit_code == 0, result.output
    assert "everything the classical pipeline needs is here" in result.output


def test_run_fails_before_the_first_scene_with_the_list(tmp_path):
    write_upstream_scene(tmp_path / "in", box_frame("scene7"))
    started = time.perf_counter()
    result = runner.invoke(app, ["run", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--profile", "foundation"])
    assert time.perf_counter() - started < 30
    assert result.exit_code == 2
    assert result.output.startswith("error: the foundation pipeline cannot run here:")
    assert "enumerate.vlm: VLM server: http://vlm.invalid/v1/models is unreachable" in result.output
    assert "segment.grounded_sam2: SAM 2 (sam2_dir)" in result.output
    assert "scene(s) failed" not in result.output
    assert not (tmp_path / "out").exists()  # no scene was started, no store opened


def test_benchmark_checks_the_pipeline_before_building_any_scene(tmp_path, monkeypatch):
    import scenecomplete.benchmark.run as bench

    def never(*args, **kwargs):
        raise AssertionError("the benchmark started before its preflight")

    monkeypatch.setattr(bench, "run_benchmark", never)
    result = runner.invoke(app, ["benchmark", "--out", str(tmp_path / "b"), "--profile", "foundation", "--limit", "1"])
    assert result.exit_code == 2 and "the foundation pipeline cannot run here" in result.output
