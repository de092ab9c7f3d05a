"""The command line: help, inspect, run, and errors that name the problem."""

from __future__ import annotations

from typer.testing import CliRunner

from scenecomplete.cli import app
from tests.flows.conftest import write_upstream_scene
from tests.pipeline.simple_backends import box_frame

runner = CliRunner(env={"COLUMNS": "200"})


def test_help_lists_the_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("inspect", "run", "demo", "benchmark"):
        assert command in result.output


def test_inspect_describes_an_upstream_folder(tmp_path):
    write_upstream_scene(tmp_path, box_frame("scene7"))
    result = runner.invoke(app, ["inspect", str(tmp_path / "scene7")])
    assert result.exit_code == 0, result.output
    assert "upstream layout, 1 frame(s)" in result.output
    assert "96 x 72" in result.output and "fx=80.00" in result.output
    assert "0.800 .. 1.000 m" in result.output


def test_inspect_missing_path_is_a_clear_error(tmp_path):
    result = runner.invoke(app, ["inspect", str(tmp_path / "nope")])
    assert result.exit_code == 2
    assert "path does not exist" in result.output


def test_run_rejects_an_unknown_profile(tmp_path):
    write_upstream_scene(tmp_path, box_frame("scene7"))
    result = runner.invoke(app, ["run", str(tmp_path), "--out", str(tmp_path / "out"), "--profile", "nope"])
    assert result.exit_code == 2
    assert "unknown profile 'nope'" in result.output


def test_benchmark_rejects_a_bad_setting_before_building_any_set(tmp_path, monkeypatch):
    monkeypatch.setenv("SCENECOMPLETE_CACHE", str(tmp_path / "cache"))
    result = runner.invoke(app, ["benchmark", "--out", str(tmp_path / "b"), "--split", "dev", "--set", "generate.voxel_size=0.004"])
    assert result.exit_code != 0
    assert "voxel_size" in result.output
    assert not (tmp_path / "cache").exists()
    result = runner.invoke(app, ["benchmark", "--out", str(tmp_path / "b"), "--split", "train"])
    assert result.exit_code == 2 and "--split must be one of test, dev" in result.output


def test_the_dev_split_is_its_own_set_of_other_seeds(tmp_path, monkeypatch):
    from scenecomplete.benchmark.run import DEV_SEEDS, default_set_root
    from scenecomplete.benchmark.scenes import DEFAULT_SEEDS

    monkeypatch.setenv("SCENECOMPLETE_CACHE", str(tmp_path))
    assert default_set_root("dev") != default_set_root("test")
    assert not set(DEV_SEEDS) & set(DEFAULT_SEEDS) and len(DEV_SEEDS) == 40
