"""The dataset loop: one failure rule for every scene, whatever it raises."""

from __future__ import annotations

import json

import pytest

from scenecomplete.errors import BudgetExceeded, InputError
from scenecomplete.model import SceneFailure, SceneStatus
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.dataset import (
    DatasetInterrupted,
    RecordingFailed,
    describe_failure,
    failure_line,
    in_process,
    one_line,
    run_scenes,
    store_recorder,
    write_run_log,
)
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, box_frame
from tests.support.plugins import RaisingGenerateConfig


def _config(**generate) -> PipelineConfig:
    stages = {stage: config() for stage, config in SIMPLE.items()}
    if generate:
        stages["generate"] = RaisingGenerateConfig(**generate)
    return PipelineConfig(profile="custom", seeds=2, stages=stages)


def _frames():
    return {
        "a": box_frame("a", boxes=((-0.1, 0.0), (0.1, 0.02))),
        "b": box_frame("b", boxes=((0.0, 0.0),)),
        "c": box_frame("c", boxes=((-0.12, 0.03), (0.0, -0.02))),
    }


@pytest.fixture
def store():
    import uuid

    return ArtifactStore(f"memory://loop-{uuid.uuid4().hex}")


def _reconstruct(store, config, workers=2):
    frames = _frames()
    return lambda scene_id: reconstruct_frame(frames[scene_id], config, store, workers=workers)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_bug_in_one_scene_is_recorded_with_its_step_and_the_rest_go_on(store, workers):
    config = _config(raises="zero_division", scenes=["a"], seed=1)
    seen = []
    run = run_scenes(in_process("abc", _reconstruct(store, config, workers)), store_recorder(store, config), on_result=seen.append)
    assert [r.status for r in run.results] == ["failed", "complete", "complete"] and seen == run.results
    assert run.kept == ["b", "c"] and run.summary() == "3 scene(s): 2 complete, 1 failed"
    [failed] = run.failed
    failure = failed.failure
    # The first object's seed 1 raised; the executor tagged it, whichever thread ran it.
    assert (failure.stage, failure.object_index, failure.seed) == ("generate", 0, 1)
    assert (failure.error, failure.message, failure.expected) == ("ZeroDivisionError", "division by zero", False)
    assert "ZeroDivisionError" in failure.traceback
    manifest = store.read_manifest("a")
    assert manifest.status is SceneStatus.FAILED and manifest.failure == failure
    assert failed.record == store.uri("scenes/a/manifest.json")
    assert failure_line("a", failure) == (
        "scene a failed in generate (object 0, seed 1): ZeroDivisionError: division by zero "
        "(an internal error; its traceback is in the scene's record)"
    )


def test_an_input_error_before_any_step_is_named_by_where_it_was_raised(store):
    from scenecomplete.pipeline.executor import failing_as

    def read(scene_id):
        with failing_as("read"):
            raise InputError(f"/data/{scene_id}/depth.png", "the file is empty (0 bytes)")

    run = run_scenes(in_process(["x"], read), store_recorder(store, _config()))
    failure = run.failed[0].failure
    assert (failure.stage, failure.error, failure.expected, failure.traceback) == ("read", "InputError", True, "")
    assert failure_line("x", failure) == "scene x failed in read: /data/x/depth.png: the file is empty (0 bytes)"


def test_a_budget_keeps_its_own_wording():
    error = BudgetExceeded("s", "exceeded the frame budget of 1 s after 2 s, in generate (object 1 of 2, seed 1 of 2)")
    failure = describe_failure(error)
    assert failure.message.startswith("exceeded the frame budget") and failure.expected
    assert failure_line("s", failure) == f"scene s failed: {failure.message}"


def test_a_failed_rerun_never_hides_a_good_result(store):
    good = _config()
    run_scenes(in_process("a", _reconstruct(store, good)), store_recorder(store, good))
    broken = _config(raises="zero_division", scenes=["a"])
    run = run_scenes(in_process("a", _reconstruct(store, broken)), store_recorder(store, broken))
    assert run.failed[0].record == "" and store.read_manifest("a").status is SceneStatus.COMPLETE
    # The run log is where that failure is kept.
    url = write_run_log(store, run, "run", log="a log line\n")
    key = url.split("://", 1)[1].split("/", 1)[1]
    document = json.loads(store.get_bytes(key))
    assert document["scenes"][0]["failure"]["error"] == "ZeroDivisionError"
    assert store.get_bytes(key.removesuffix(".json") + ".log") == b"a log line\n"


def test_ctrl_c_stops_the_loop_and_says_what_was_kept(store):
    config = _config(raises="keyboard_interrupt", scenes=["b"])
    with pytest.raises(DatasetInterrupted) as caught:
        run_scenes(in_process("abc", _reconstruct(store, config)), store_recorder(store, config), scene_ids="abc")
    interrupted = caught.value
    assert isinstance(interrupted, KeyboardInterrupt)
    assert (interrupted.run.kept, interrupted.running, interrupted.unstarted) == (["a"], "b", ["c"])
    assert store.read_manifest("b") is None and store.read_manifest("c") is None
    assert str(interrupted) == (
        "interrupted: kept 1 committed scene(s) (a); b was not committed; 1 not started; "
        "a rerun resumes from the stored steps"
    )


def test_a_failure_that_cannot_be_recorded_stops_the_run():
    def refuse(scene_id: str, failure: SceneFailure) -> str:
        raise PermissionError(13, "Permission denied", "/out/scenes")

    started = []

    def fail(scene_id):
        started.append(scene_id)
        raise InputError(scene_id, "bad")

    with pytest.raises(RecordingFailed, match=r"scene a failed \(a: bad\) and its failure could not be recorded: PermissionError"):
        run_scenes(in_process("ab", fail), refuse)
    assert started == ["a"]


def test_messages_become_one_line():
    assert one_line("OpenCV(4.9) error:\n  (-215:Assertion failed)\n\t!buf.empty()") == (
        "OpenCV(4.9) error: (-215:Assertion failed) !buf.empty()"
    )
    assert len(one_line("x" * 5000)) == 2000
    assert describe_failure(RuntimeError("")).message == "RuntimeError"
