"""A frame's budget: a scene over its time or object limit fails promptly, says why, and resumes."""

from __future__ import annotations

import re
import time
import uuid
from typing import ClassVar

import numpy as np
import pytest
from typer.testing import CliRunner

from scenecomplete.errors import BudgetExceeded, ConfigError
from scenecomplete.model import RGBDFrame, SceneStatus
from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.export import stage_provenance
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, BoxGenerate, box_frame

SLEEP = 1.0  # per generate call; 2 objects x 2 seeds: an unbudgeted run sleeps 4 s
BUDGET = 0.5
STAGE = re.compile(r"in (enumerate|segment|inpaint|generate|scale|register|select)\b")


class _Sleepy(BoxGenerate):
    def __init__(self, config: SleepyGenerateConfig) -> None:
        self.config = config

    def generate(self, request, seed):
        time.sleep(self.config.sleep)
        return super().generate(request, seed)


class SleepyGenerateConfig(BackendConfig):
    """generate: the simple box, after a sleep (which changes no result, so no key)."""

    stage: ClassVar[str] = "generate"
    name: ClassVar[str] = "sleepy"
    version: ClassVar[str] = "1"

    sleep: float = SLEEP

    def key_params(self):
        return self.model_dump(mode="json", exclude={"sleep"})

    def build(self):
        return _Sleepy(self)


def _config(budget: float | None = BUDGET, max_objects: int | None = 40, seeds: int = 2, sleep: float = SLEEP):
    stages = {stage: config() for stage, config in SIMPLE.items()}
    stages["generate"] = SleepyGenerateConfig(sleep=sleep)
    return PipelineConfig(profile="custom", seeds=seeds, stages=stages, frame_budget_s=budget, max_objects=max_objects)


@pytest.fixture
def store() -> ArtifactStore:
    return ArtifactStore(f"memory://budget-{uuid.uuid4().hex}")


def _calls(manifest) -> dict[str, int]:
    return {timing.stage: timing.calls for timing in manifest.timings}


@pytest.mark.parametrize("workers", [1, 2])
def test_a_scene_over_its_budget_fails_promptly_and_says_where(store, workers):
    started = time.perf_counter()
    with pytest.raises(BudgetExceeded) as raised:
        reconstruct_frame(box_frame("slow"), _config(), store, workers=workers)
    seconds = time.perf_counter() - started
    # The step running at the deadline ends (one or, on two threads, two sleeps), nothing starts
    # after it: well under the 4 s of sleep the whole scene needs.
    assert seconds < 3.0
    message = str(raised.value)
    assert message.startswith("scene slow: exceeded the frame budget of 0.5 s after ")
    assert STAGE.search(message), message
    assert "--set frame_budget_s=" in message
    manifest = store.read_manifest("slow")
    assert manifest.status is SceneStatus.FAILED
    assert manifest.message == message
    assert manifest.objects == () and manifest.files == {}  # nothing that looks like a result
    assert manifest.frame is not None and manifest.frame.scene_id == "slow"


def test_the_message_names_the_object_and_seed_of_per_object_work(store):
    # The first generate call starts well inside the budget and sleeps past it: what would
    # start next is scale of the first object's first seed.
    with pytest.raises(BudgetExceeded, match=r"in scale \(object 1 of 2, seed 1 of 2\)"):
        reconstruct_frame(box_frame("slow"), _config(budget=0.8, sleep=1.5), store)


def test_a_rerun_with_a_larger_budget_completes_from_the_stored_steps(store):
    with pytest.raises(BudgetExceeded):
        reconstruct_frame(box_frame("slow"), _config(), store)
    manifest = reconstruct_frame(box_frame("slow"), _config(budget=120.0, sleep=0.0), store)
    assert manifest.status is SceneStatus.COMPLETE and len(manifest.objects) == 2
    assert store.read_manifest("slow") == manifest
    calls = _calls(manifest)
    assert calls["enumerate"] == 0 and calls["segment"] == 0  # read back, not recomputed
    assert calls["generate"] < 4  # the generate that ran before the deadline was kept


def test_the_limits_enter_no_key(store):
    first = reconstruct_frame(box_frame(), _config(budget=None, max_objects=None, sleep=0.0), store)
    again = reconstruct_frame(box_frame(), _config(budget=60.0, max_objects=5, sleep=0.0), store)
    assert set(_calls(again).values()) == {0}
    assert again.stages == first.stages
    assert stage_provenance(_config(budget=1.0)) == stage_provenance(_config(budget=None))


def test_too_many_objects_fail_before_any_per_object_work(store):
    frame = box_frame("crowd", boxes=((-0.12, 0.03), (0.0, -0.02), (0.12, 0.0)))
    started = time.perf_counter()
    with pytest.raises(BudgetExceeded) as raised:
        reconstruct_frame(frame, _config(budget=None, max_objects=2, sleep=5.0), store)
    assert time.perf_counter() - started < 3.0  # no generate (5 s each) was started
    message = str(raised.value)
    assert message.startswith("scene crowd: segmentation found 3 objects, more than max_objects=2")
    assert "--set max_objects=" in message
    manifest = store.read_manifest("crowd")
    assert manifest.status is SceneStatus.FAILED and manifest.message == message
    # The segmentation was kept: with room for three objects the scene completes from it.
    done = reconstruct_frame(frame, _config(budget=None, max_objects=3, sleep=0.0), store)
    assert done.status is SceneStatus.COMPLETE and _calls(done)["segment"] == 0


def test_a_failed_budget_never_hides_a_good_result(store):
    good = reconstruct_frame(box_frame(), _config(budget=None, sleep=0.0), store)
    frame = box_frame()
    with pytest.raises(BudgetExceeded):
        reconstruct_frame(frame, _config(budget=1e-6, sleep=0.0, seeds=3), store)
    assert store.read_manifest("boxes") == good


def test_limits_are_set_by_name_in_overrides_and_files(tmp_path):
    assert load_pipeline_config().frame_budget_s == 300.0 and load_pipeline_config().max_objects == 40
    config = load_pipeline_config(overrides={"frame_budget_s": 600, "max_objects": None})
    assert config.frame_budget_s == 600.0 and config.max_objects is None
    config_file = tmp_path / "pipeline.yaml"
    config_file.write_text("frame_budget_s: null\nmax_objects: 12\n")
    config = load_pipeline_config(config_file=config_file)
    assert config.frame_budget_s is None and config.max_objects == 12
    with pytest.raises(ConfigError, match="frame_budget_s: Input should be greater than 0"):
        load_pipeline_config(overrides={"frame_budget_s": 0})


def test_the_cli_prints_one_line_per_failed_scene_and_goes_on(tmp_path):
    from scenecomplete.cli import app
    from tests.backends.classical.tabletop_scenes import cluttered_scene
    from tests.flows.conftest import write_upstream_scene

    # The classical profile (the CLI's default) finds the cluttered table's 4 objects, and one
    # object in the box frame.
    dataset = tmp_path / "frames"
    cluttered = cluttered_scene(np.random.default_rng(0)).frame
    write_upstream_scene(dataset, RGBDFrame("crowd", cluttered.rgb, cluttered.depth, cluttered.intrinsics))
    write_upstream_scene(dataset, box_frame("single", boxes=((-0.12, 0.03), (0.0, -0.02), (0.12, 0.0))))
    out = tmp_path / "out"
    args = ["run", str(dataset), "--out", str(out), "--seeds", "1", "--workers", "1", "--set", "max_objects=2"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if "max_objects=2" in line]
    assert lines == [
        "scene crowd failed: segmentation found 4 objects, more than max_objects=2 (4 x 1 seeds = 4 hypotheses "
        "to complete); check the segmentation, or raise it with --set max_objects=..."
    ]
    assert "single: complete" in result.output
    store = ArtifactStore(str(out))
    assert store.read_manifest("crowd").status is SceneStatus.FAILED
    assert store.read_manifest("single").status is SceneStatus.COMPLETE


def test_the_cli_names_the_budget_and_the_stage(tmp_path):
    from scenecomplete.cli import app
    from tests.flows.conftest import write_upstream_scene

    write_upstream_scene(tmp_path / "frames", box_frame("slow"))
    args = ["run", str(tmp_path / "frames"), "--out", str(tmp_path / "out"), "--set", "frame_budget_s=0.001"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    [line] = [line for line in result.output.splitlines() if "frame budget" in line]
    assert line.startswith("scene slow failed: exceeded the frame budget of 0.001 s after ")
    assert STAGE.search(line) and line.endswith("raise it with --set frame_budget_s=... (null: no budget)")
