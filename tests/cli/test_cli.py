"""The command line: help, inspect, run, and errors that name the problem on one line."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from scenecomplete.cli import app
from scenecomplete.model import SceneStatus
from scenecomplete.storage import ArtifactStore
from tests.flows.conftest import write_upstream_scene
from tests.pipeline.simple_backends import box_frame
from tests.support.plugins import SIMPLE_YAML, install_test_plugins, raising_yaml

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


# ---------------------------------------------------------------------------- a dataset run's failures


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    """The simple test backends, installed as plugins the command line can name."""
    monkeypatch.syspath_prepend(str(install_test_plugins(tmp_path / "plugins")))


def _frames(root, *names):
    """One small frame of boxes per folder name, in the upstream layout; each frame its own
    (identical frames would share every cached step, and a backend would run for the first only)."""
    for number, name in enumerate(names):
        boxes = ((-0.1 + 0.01 * number, 0.0), (0.1, 0.02))
        write_upstream_scene(root, box_frame("frame", boxes=boxes)).rename(root / name)
    return root


def _run(tmp_path, dataset, yaml_text=SIMPLE_YAML, *extra, out=None):
    config = tmp_path / "pipeline.yaml"
    config.write_text(yaml_text)
    out = out or tmp_path / "out"
    args = ["run", str(dataset), "--out", str(out), "--config", str(config), "--seeds", "2", *extra]
    return runner.invoke(app, args), ArtifactStore(str(out))


def _lines(result, text):
    return [line for line in result.output.splitlines() if text in line]


def test_a_zero_byte_depth_that_sorts_first_fails_alone_with_a_record(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a_empty", "b", "c")
    (dataset / "a_empty" / "depth.png").write_bytes(b"")
    result, store = _run(tmp_path, dataset)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    [line] = _lines(result, "scene a_empty failed")
    assert line.startswith("scene a_empty failed in read: ") and "depth.png" in line
    failed = store.read_manifest("a_empty")
    assert failed.status is SceneStatus.FAILED and "depth.png" in failed.message
    assert failed.failure.stage == "read" and failed.failure.expected
    assert [store.read_manifest(s).status for s in ("b", "c")] == [SceneStatus.COMPLETE] * 2
    [done] = _lines(result, "b: complete")  # it says where the scene is, as its manifest names it
    assert done.endswith(store.uri(store.read_manifest("b").files["scene_glb"].key))
    assert "/scenes/b/v/" in done
    [summary] = _lines(result, "of 3 scene(s) failed")
    assert summary.startswith("1 of 3 scene(s) failed; each has a failed manifest at ")
    log_url = summary.rsplit("this run's log: ", 1)[1]
    log = json.loads(ArtifactStore(str(tmp_path / "out")).get_bytes(log_url.split(str(tmp_path / "out") + "/", 1)[1]))
    assert [(s["scene_id"], s["status"]) for s in log["scenes"]] == [("a_empty", "failed"), ("b", "complete"), ("c", "complete")]
    assert log["scenes"][0]["failure"]["stage"] == "read"


def test_colliding_and_non_ascii_folder_names_each_run_as_their_own_scene(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "b c", "b_c", "日本語")
    result, store = _run(tmp_path, dataset)
    assert result.exit_code == 0, result.output
    ids = sorted(store.committed_scenes())
    assert len(ids) == 3 and ids[0] == "b_c"
    assert re.fullmatch(r"b_c-[0-9a-f]{8}", ids[1]) and re.fullmatch(r"scene-[0-9a-f]{8}", ids[2])
    sources = {s: store.read_manifest(s).frame.source for s in ids}
    assert sources[ids[1]].endswith("b c") and sources[ids[2]].endswith("日本語")


def test_an_internal_error_is_one_line_and_its_traceback_goes_to_the_record(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a", "b")
    result, store = _run(tmp_path, dataset, raising_yaml("zero_division", ["a"], seed=1), "--workers", "2")
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    [line] = _lines(result, "scene a failed")
    assert re.fullmatch(
        r"scene a failed in generate \(object \d+, seed 1\): ZeroDivisionError: division by zero "
        r"\(an internal error; its traceback is in the scene's record\)",
        line,
    ), line
    failure = store.read_manifest("a").failure
    assert (failure.stage, failure.seed, failure.error, failure.expected) == ("generate", 1, "ZeroDivisionError", False)
    assert "ZeroDivisionError" in failure.traceback and "def generate" not in failure.traceback
    assert "in generate" in failure.traceback  # the frame of the test backend that raised
    assert store.read_manifest("b").status is SceneStatus.COMPLETE
    [log] = [k for k in store.list("runs") if k.endswith(".log")]
    assert "ZeroDivisionError" in store.get_bytes(log).decode()


def test_ctrl_c_inside_a_scene_stops_at_once_and_says_what_was_kept(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a", "b", "c")
    result, store = _run(tmp_path, dataset, raising_yaml("keyboard_interrupt", ["b"]), "--workers", "2")
    assert result.exit_code == 130, result.output
    assert "Traceback" not in result.output
    [line] = _lines(result, "interrupted")
    assert line == (
        "interrupted: kept 1 committed scene(s) (a); b was not committed; 1 not started; "
        "a rerun resumes from the stored steps"
    )
    assert store.read_manifest("a").status is SceneStatus.COMPLETE
    assert store.read_manifest("b") is None and store.read_manifest("c") is None


def test_messages_print_brackets_literally(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a", "b")
    (dataset / "a" / "cam_K.txt").write_text("[/red] [[fx, s, cx]\n")
    result, store = _run(tmp_path, dataset, SIMPLE_YAML, out=tmp_path / "out[red]x[/]")
    assert result.exit_code == 1, result.output
    [line] = _lines(result, "scene a failed")
    assert "cam_K.txt" in line and "Traceback" not in result.output
    assert f"{tmp_path}/out[red]x[/]/scenes/<scene>/manifest.json" in result.output
    missing = runner.invoke(app, ["inspect", str(tmp_path / "[bold]nope[/bold]")])
    assert missing.exit_code == 2
    assert missing.output.strip() == f"error: {tmp_path}/[bold]nope[/bold]: path does not exist"


@pytest.mark.parametrize(
    ("out", "expected"),
    [
        ("a_file", r"error: .*/a_file: --out is a file; it must be a folder or a storage URL"),
        ("nosuchscheme://bucket/x", r"error: nosuchscheme://bucket/x: cannot open --out: Protocol not known: nosuchscheme"),
    ],
)
def test_an_unusable_out_is_one_line_not_a_traceback(tmp_path, plugins, out, expected):
    dataset = _frames(tmp_path / "frames", "a")
    (tmp_path / "a_file").write_text("not a folder")
    target = tmp_path / out if out == "a_file" else out
    result = runner.invoke(app, ["run", str(dataset), "--out", str(target)])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    [line] = [line for line in result.output.splitlines() if line.strip()]
    assert re.fullmatch(expected, line), line


def test_workers_must_be_positive(tmp_path):
    dataset = _frames(tmp_path / "frames", "a")
    for workers in ("0", "-3"):
        result = runner.invoke(app, ["run", str(dataset), "--out", str(tmp_path / "out"), "--workers", workers])
        assert result.exit_code == 2 and "--workers" in result.output


def test_a_config_value_of_the_wrong_type_and_an_unknown_scene_are_one_line(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a")
    result, _ = _run(tmp_path, dataset, SIMPLE_YAML + "seeds: many\n")
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: invalid pipeline configuration in ") and "'many'" in result.output
    result, store = _run(tmp_path, dataset, SIMPLE_YAML, "--scene", "nope")
    assert result.exit_code == 2
    assert result.output.strip() == f"error: {dataset}: no scene 'nope' in this upstream dataset (1 scene(s); `scenecomplete inspect` lists them)"
    assert store.read_manifest("nope") is None


def test_the_config_files_seeds_hold_unless_the_command_line_sets_them(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a")
    config = tmp_path / "pipeline.yaml"
    config.write_text(SIMPLE_YAML + "seeds: 1\n")
    for extra, expected in (([], 1), (["--seeds", "3"], 3)):
        out = tmp_path / f"out{expected}"
        result = runner.invoke(app, ["run", str(dataset), "--out", str(out), "--config", str(config), *extra])
        assert result.exit_code == 0, result.output
        manifest = ArtifactStore(str(out)).read_manifest("a")
        assert {len(placed.hypotheses) for placed in manifest.objects} == {expected}


def test_shards_split_a_run_with_every_scene_done_once(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", *(f"f{i}" for i in range(6)))
    first, store = _run(tmp_path, dataset, SIMPLE_YAML, "--shard", "0/2")
    second, _ = _run(tmp_path, dataset, SIMPLE_YAML, "--shard", "1/2")
    assert first.exit_code == 0 and second.exit_code == 0, first.output + second.output
    done = [_lines(result, ": complete") for result in (first, second)]
    assert len(done[0]) + len(done[1]) == 6 and done[0] and done[1]
    assert sorted(store.committed_scenes()) == [f"f{i}" for i in range(6)]
    bad, _ = _run(tmp_path, dataset, SIMPLE_YAML, "--shard", "2/2")
    assert bad.exit_code != 0 and "shard" in bad.output and "Traceback" not in bad.output


def test_samples_draw_scenes_beside_the_top1_and_set_the_hypotheses(tmp_path, plugins):
    dataset = _frames(tmp_path / "frames", "a")
    config = tmp_path / "pipeline.yaml"
    config.write_text(SIMPLE_YAML.replace("select: simple\n", "select: classical\n"))
    for extra, hypotheses in (([], 4), (["--seeds", "3"], 3)):
        out = tmp_path / f"out{hypotheses}"
        result = runner.invoke(app, ["run", str(dataset), "--out", str(out), "--config", str(config), "--samples", "3",
                                     *extra])
        assert result.exit_code == 0, result.output
        store = ArtifactStore(str(out))
        manifest = store.read_manifest("a")
        assert {len(placed.hypotheses) for placed in manifest.objects} == {hypotheses}
        assert "samples" in manifest.files and "sample/0/scene_glb" in manifest.files
        assert manifest.files["scene_glb"].key.endswith(f"v/{manifest.version}/scene.glb")
    result = runner.invoke(app, ["run", str(dataset), "--out", str(tmp_path / "o"), "--samples", "0"])
    assert result.exit_code == 2 and "--samples" in result.output
