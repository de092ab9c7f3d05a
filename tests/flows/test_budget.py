"""A frame's budget under Prefect: the scene flow stops starting tasks; the dataset flow goes on."""

from __future__ import annotations

import pytest
from prefect.task_runners import ThreadPoolTaskRunner

from flows.dataset import reconstruct_dataset
from flows.scene import reconstruct_scene_flow
from scenecomplete.errors import BudgetExceeded
from scenecomplete.model import SceneStatus
from scenecomplete.storage import ArtifactStore
from tests.flows.backends import counting_config, read_calls


def test_scene_flow_over_its_budget_starts_no_more_tasks(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    # scene2: 3 objects x 4 seeds = 12 generate tasks of 1 s each on 4 threads. The first wave
    # cannot end before the 0.5 s deadline, so no task after it computes.
    config = counting_config(tmp_path, seeds=4, sleep=1.0).model_copy(update={"frame_budget_s": 0.5})
    flow = reconstruct_scene_flow.with_options(task_runner=ThreadPoolTaskRunner(max_workers=4))
    with pytest.raises(BudgetExceeded, match=r"^scene scene2: exceeded the frame budget of 0.5 s after .* in \w+"):
        flow(str(box_dataset), "scene2", out, config=config)
    assert len(read_calls(tmp_path / "generate.log")) <= 4
    manifest = ArtifactStore(out).read_manifest("scene2")
    assert manifest.status is SceneStatus.FAILED and "frame budget of 0.5 s" in manifest.message
    assert manifest.files == {}


def test_dataset_flow_records_a_crowded_scene_and_goes_on(box_dataset, tmp_path):
    out = f"file://{tmp_path}/out"
    config = counting_config(tmp_path, seeds=1).model_copy(update={"max_objects": 2})
    state = reconstruct_dataset(str(box_dataset), out, config=config, return_state=True)
    assert state.is_failed()
    summary = state.result(raise_on_failure=False)
    by_scene = {o.scene_id: o for o in summary.outcomes}
    assert {s: o.status for s, o in by_scene.items()} == {"scene0": "complete", "scene1": "complete", "scene2": "failed"}
    assert by_scene["scene2"].message.startswith("segmentation found 3 objects, more than max_objects=2")
    assert ArtifactStore(out).read_manifest("scene2").message == by_scene["scene2"].message
