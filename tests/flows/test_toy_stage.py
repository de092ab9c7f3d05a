"""A stage added as one row of the step table runs under Prefect too: its own task in the scene
flow, a step inside the scene task of the dataset flow, and counted in the dataset's summary."""

from __future__ import annotations

from flows.dataset import reconstruct_dataset
from flows.scene import reconstruct_scene_flow
from scenecomplete.model import SceneStatus
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig
from tests.pipeline.simple_backends import SIMPLE
from tests.support.toy_stage import InspectConfig, with_inspect


def _config() -> PipelineConfig:
    return PipelineConfig(
        profile="custom", seeds=2, stages={**{s: make() for s, make in SIMPLE.items()}, "inspect": InspectConfig()}
    )


def test_a_stage_added_as_one_row_runs_under_prefect(box_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(steps, "STEPS", with_inspect(steps.STEPS))
    manifest = reconstruct_scene_flow(str(box_dataset), "scene0", f"file://{tmp_path}/out", config=_config())
    assert manifest.status is SceneStatus.COMPLETE
    assert {t.stage: t.calls for t in manifest.timings}["inspect"] == 4
    again = reconstruct_scene_flow(str(box_dataset), "scene0", f"file://{tmp_path}/out", config=_config())
    assert {t.stage: t.calls for t in again.timings}["inspect"] == 0  # served from its stored result

    summary = reconstruct_dataset(str(box_dataset), f"file://{tmp_path}/out2", config=_config())
    assert summary.completed == 3
    hypotheses = sum(2 * count for count in (2, 1, 3))  # the three scenes' boxes, two seeds each
    assert summary.stages["inspect"].total == hypotheses == summary.stages["inspect"].computed
