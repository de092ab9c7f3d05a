"""The step table is the pipeline: its rows match their step functions, and what derives from it
(the stage list, per-stage call counts, the graph's order) follows the rows."""

from __future__ import annotations

import inspect
import uuid

import pytest

from scenecomplete.model import SceneStatus
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.pipeline.table import Step, calls_per_scene
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import SIMPLE, box_frame
from tests.support.toy_stage import InspectConfig, with_inspect


@pytest.mark.parametrize("step", steps.STEPS, ids=lambda s: s.stage)
def test_a_rows_inputs_are_its_step_functions_parameters(step):
    parameters = list(inspect.signature(step.run).parameters)
    assert parameters[:2] == ["store", "config"] and parameters[-1] == "budget"
    assert tuple(parameters[2:-1]) == step.inputs
    assert inspect.signature(step.run).return_annotation in (step.result, step.result.__name__)


def test_every_input_is_made_before_it_is_read():
    made = {"frame_ref"}
    for step in steps.STEPS:
        loop = {"object_index", "seed"} if step.per == "hypothesis" else set()
        missing = set(step.inputs) - made - loop
        assert not missing, f"{step.stage} reads {missing} before any row makes it"
        for key in step.key:
            assert key.name in step.inputs, f"{step.stage}'s key reads {key.name}, which is not an input"
        assert step.seed is None or step.seed in step.inputs
        made.add(step.output)


def test_the_stage_list_is_the_tables():
    assert steps.stage_names() == tuple(step.stage for step in steps.STEPS)
    assert len(set(steps.stage_names())) == len(steps.stage_names())
    assert list(PipelineConfig.model_validate_json(load_pipeline_config().model_dump_json()).stages) == list(steps.stage_names())


def test_calls_per_scene_follow_the_fan_out():
    assert calls_per_scene(steps.STEPS, 6) == {
        "enumerate": 1, "segment": 1, "inpaint": 6, "generate": 6, "scale": 6, "register": 6, "select": 1, "simulate": 1,
    }  # fmt: skip
    assert calls_per_scene(steps.STEPS, 0) == {
        "enumerate": 1, "segment": 1, "inpaint": 0, "generate": 0, "scale": 0, "register": 0, "select": 0, "simulate": 0,
    }  # fmt: skip


def test_a_call_with_a_wrong_input_is_named():
    step = steps.step_of("generate")
    with pytest.raises(TypeError, match="missing \\['inpainted'\\]"):
        step.bind(("frame", "segmentation"), {})
    with pytest.raises(TypeError, match="takes 3 inputs"):
        step.bind((1, 2, 3, 4), {})
    assert isinstance(step, Step)



def test_a_stage_added_as_one_row_runs_end_to_end_in_process(monkeypatch):
    monkeypatch.setattr(steps, "STEPS", with_inspect(steps.STEPS))
    config = PipelineConfig(
        profile="custom", seeds=2, stages={**{s: make() for s, make in SIMPLE.items()}, "inspect": InspectConfig()}
    )
    store = ArtifactStore(f"memory://toy-{uuid.uuid4().hex}")
    manifest = reconstruct_frame(box_frame(), config, store)
    assert manifest.status is SceneStatus.COMPLETE and len(manifest.objects) == 2
    calls = {t.stage: t.calls for t in manifest.timings}
    assert calls["inspect"] == 4 and calls["register"] == 4  # two objects x two seeds
    assert manifest.stages["inspect"].backend == "toy"
    assert list(manifest.stages) == list(steps.stage_names())
    # Stored and keyed like any step: a rerun computes nothing.
    again = reconstruct_frame(box_frame(), config, store)
    assert all(t.calls == 0 for t in again.timings)
