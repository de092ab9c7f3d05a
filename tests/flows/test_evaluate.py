"""The benchmark as a flow: reconstruct a dataset with ground truth, score it, report it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import (
    ArtifactFilter,
    ArtifactFilterKey,
    FlowRunFilter,
    FlowRunFilterId,
)

from flows.evaluate import evaluate_dataset
from scenecomplete.datasets.bop import (
    BopObjectRecord,
    write_bop_frame,
    write_bop_models,
)
from scenecomplete.evaluation import MetricsConfig
from scenecomplete.model import Pose
from scenecomplete.storage import ArtifactStore
from tests.flows.backends import config
from tests.pipeline.simple_backends import TABLE_DEPTH, box_frame

CUBE = 0.08  # box_frame's boxes: 8 cm faces, 20 cm in front of the table
SMALL = MetricsConfig(
    n_volume_samples=20_000, n_object_volume_samples=4_000, n_surface_points=256, n_object_surface_points=128
)


@pytest.fixture
def box_bop(tmp_path) -> Path:
    """Two box scenes as a BOP dataset, with exact ground truth (8 cm cubes)."""
    root = tmp_path / "bop"
    for index, boxes in enumerate([((-0.1, 0.0), (0.1, 0.02)), ((0.0, 0.0),)]):
        frame = box_frame(f"s{index}", boxes=boxes)
        camera, z = frame.intrinsics, TABLE_DEPTH - 0.2
        records = []
        for x, y in boxes:
            u0, u1 = camera.fx * (x - 0.04) / z + camera.cx, camera.fx * (x + 0.04) / z + camera.cx
            v0, v1 = camera.fy * (y - 0.04) / z + camera.cy, camera.fy * (y + 0.04) / z + camera.cy
            mask = np.zeros(frame.shape, dtype=bool)
            mask[int(v0) : int(v1), int(u0) : int(u1)] = True
            pose = Pose.from_matrix(trimesh.transformations.translation_matrix([x, y, z + CUBE / 2]))
            records.append(BopObjectRecord(obj_id=1, pose=pose, visible_mask=mask, amodal_mask=mask))
        plane = np.array([0.0, 0.0, -1.0, TABLE_DEPTH])
        write_bop_frame(str(root), "test", index, 0, frame.rgb, frame.depth, camera, records, table_plane=plane)
    write_bop_models(str(root), {1: trimesh.creation.box(extents=(CUBE, CUBE, CUBE))}, names={1: "cube"})
    return root


def test_evaluate_dataset_scores_every_scene_beside_the_baselines(box_bop, tmp_path):
    out = f"file://{tmp_path}/out"
    state = evaluate_dataset(str(box_bop), out, config=config(), metrics=SMALL, return_state=True)
    assert state.is_completed()
    result = state.result()
    assert sorted(result["scenes"]) == ["test-000000-000000", "test-000001-000000"]
    # The simulate stage's refined poses are scored as their own row.
    assert set(result["methods"]) == {
        "pipeline",
        "pipeline_seed0",
        "pipeline_best_of_k",
        "pipeline_refined",
        "partial",
        "hull_extrude",
    }
    pipeline = result["methods"]["pipeline"]
    # Boxes extruded back to the table around 8 cm cubes: overlapping, not equal.
    assert 0.2 < pipeline["miou"] < 0.9 and pipeline["objects"] == 3
    assert result["methods"]["partial"]["miou"] < pipeline["miou"]
    assert result["summary"].completed == 2

    # The dataset table carries the metrics and previews; the store has every scene's record.
    flow_run_id = state.state_details.flow_run_id
    with get_client(sync_client=True) as client:
        artifacts = client.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["evaluation-summary"])),
            flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])),
        )
    assert len(artifacts) == 1 and artifacts[0].type == "table"
    rows = json.loads(artifacts[0].data) if isinstance(artifacts[0].data, str) else artifacts[0].data
    assert [row["scene"] for row in rows] == sorted(result["scenes"])
    assert all(row["miou"] is not None and row["preview"].endswith("preview.png") for row in rows)
    store = ArtifactStore(out)
    reports = [key for key in store.list("runs") if key.startswith("runs/evaluation-")]
    assert len(reports) == 1
    document = store.get_json(reports[0])
    assert {row["scene_id"] for row in document["scenes"]} == set(result["scenes"])

    # Scoring what is committed computes nothing and gives the same numbers.
    again = evaluate_dataset(
        str(box_bop), out, config=config(), metrics=SMALL, reconstruct=False, return_state=True
    ).result()
    assert sum(c.computed for c in again["summary"].stages.values()) == 0
    assert again["methods"]["pipeline"]["miou"] == pytest.approx(pipeline["miou"])
