"""The step table is the pipeline: its rows match their step functions, and what derives from it
(the stage list, per-stage call counts, the graph's order) follows the rows."""

from __future__ import annotations

import inspect

import pytest

from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.table import Step, calls_per_scene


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
    assert steps.STAGES == tuple(step.stage for step in steps.STEPS)
    assert len(set(steps.STAGES)) == len(steps.STAGES)
    assert list(PipelineConfig.model_validate_json(load_pipeline_config().model_dump_json()).stages) == list(steps.STAGES)


def test_calls_per_scene_follow_the_fan_out():
    assert calls_per_scene(steps.STEPS, 6) == {
        "enumerate": 1, "segment": 1, "inpaint": 6, "generate": 6, "scale": 6, "register": 6, "select": 1,
    }  # fmt: skip
    assert calls_per_scene(steps.STEPS, 0) == {
        "enumerate": 1, "segment": 1, "inpaint": 0, "generate": 0, "scale": 0, "register": 0, "select": 0,
    }  # fmt: skip


def test_a_call_with_a_wrong_input_is_named():
    step = steps.STEP_OF["generate"]
    with pytest.raises(TypeError, match="missing \\['inpainted'\\]"):
        step.bind(("frame", "segmentation"), {})
    with pytest.raises(TypeError, match="takes 3 inputs"):
        step.bind((1, 2, 3, 4), {})
    assert isinstance(step, Step)

