"""The scene graph in-process: outputs, caching, and recomputing exactly what a change affects."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
import trimesh

from scenecomplete.model import SceneStatus
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.pipeline.simple_backends import REGISTER_V2, SIMPLE, box_frame


def _config(seeds: int = 2, **replace) -> PipelineConfig:
    stages = {stage: (replace.get(stage) or config)() for stage, config in SIMPLE.items()}
    return PipelineConfig(profile="custom", seeds=seeds, stages=stages)


@pytest.fixture
def store() -> ArtifactStore:
    return ArtifactStore(f"memory://graph-{uuid.uuid4().hex}")


def _calls(manifest) -> dict[str, int]:
    return {timing.stage: timing.calls for timing in manifest.timings}


def test_scene_is_reconstructed_and_committed(store):
    manifest = reconstruct_frame(box_frame(), _config(), store)
    assert manifest.status is SceneStatus.COMPLETE
    assert store.read_manifest("boxes") == manifest
    assert len(manifest.objects) == 2
    for placed in manifest.objects:
        assert [h.provenance.seed for h in placed.hypotheses] == [0, 1]  # tightest box first
        mesh = store.get_mesh(placed.mesh)
        assert mesh.is_watertight
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)  # object frame is centred
        centre = placed.pose.translation
        assert 0.8 < centre[2] < 1.0
    glb = trimesh.load(store.fs.open(store.path(manifest.files["scene_glb"].key), "rb"), file_type="glb")
    assert len(glb.geometry) == 2
    preview = store.get_image(manifest.files["preview"])
    assert preview.shape == (72, 192, 3)
    poses = store.get_json(manifest.files["poses"])
    assert [o["index"] for o in poses["objects"]] == [0, 1]


def test_rerun_computes_nothing(store):
    first = reconstruct_frame(box_frame(), _config(), store)
    assert _calls(first) == {"enumerate": 1, "segment": 1, "inpaint": 4, "generate": 4, "scale": 4, "register": 4, "select": 1, "simulate": 1}
    second = reconstruct_frame(box_frame(), _config(), store)
    assert set(_calls(second).values()) == {0}
    assert [o.pose for o in second.objects] == [o.pose for o in first.objects]


def test_changed_register_version_recomputes_only_downstream(store):
    reconstruct_frame(box_frame(), _config(), store)
    changed = reconstruct_frame(box_frame(), _config(register=REGISTER_V2), store)
    assert _calls(changed) == {"enumerate": 0, "segment": 0, "inpaint": 0, "generate": 0, "scale": 0, "register": 4, "select": 1, "simulate": 1}
    assert changed.stages["register"].version == "2"


def test_more_seeds_reuse_the_first_ones(store):
    reconstruct_frame(box_frame(), _config(seeds=2), store)
    more = reconstruct_frame(box_frame(), _config(seeds=3), store)
    assert _calls(more)["generate"] == 2  # only seed 2 of each object is new


def test_empty_table_gives_an_empty_reconstruction(store):
    manifest = reconstruct_frame(box_frame("empty", boxes=()), _config(), store)
    assert manifest.status is SceneStatus.EMPTY
    assert manifest.objects == ()
    assert "empty table" in manifest.message
    assert store.read_manifest("empty") == manifest


def test_thread_pool_gives_the_same_scene(store):
    sequential = reconstruct_frame(box_frame(), _config(seeds=3), store)
    other = ArtifactStore(f"memory://graph-{uuid.uuid4().hex}")
    parallel = reconstruct_frame(box_frame(), _config(seeds=3), other, workers=2)
    assert [o.pose for o in parallel.objects] == [o.pose for o in sequential.objects]
    assert [[h.provenance.seed for h in o.hypotheses] for o in parallel.objects] == [
        [h.provenance.seed for h in o.hypotheses] for o in sequential.objects
    ]
    assert _calls(parallel) == _calls(sequential)


def test_non_metric_shapes_start_registration_on_the_observation():
    from scenecomplete.model import ArtifactRef, CameraIntrinsics, Pose
    from scenecomplete.pipeline.results import GenerateResult
    from scenecomplete.pipeline.steps import initial_pose

    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    view = Pose.from_rotation_translation(rotation, [0.0, 0.0, 4.5])  # a virtual camera 4.5 units away
    camera = CameraIntrinsics(fx=100, fy=100, cx=50, cy=50, width=100, height=100)
    ref = ArtifactRef(key="a/b.ply", sha256="0" * 64, media_type="model/ply", size=1)
    generated = GenerateResult(digest="d", object_index=0, seed=0, mesh=ref, view_pose=view, view_intrinsics=camera, metric=False)
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    mesh.apply_translation([5.0, 5.0, 5.0])  # the generator's frame is arbitrary
    points = np.array([[0.0, 0.0, 0.8], [0.02, 0.0, 0.8], [0.0, 0.02, 0.8]])
    pose = initial_pose(generated, mesh, points)
    np.testing.assert_allclose(pose.rotation, rotation)
    centre = pose.apply(mesh.bounds.mean(axis=0)[None])[0]
    assert np.linalg.norm(centre - points.mean(axis=0)) == pytest.approx(np.linalg.norm(mesh.extents) / 4, rel=1e-6)
    assert centre[2] > 0.8  # behind the visible surface

    metric = generated.model_copy(update={"metric": True, "view_pose": Pose.identity()})
    assert initial_pose(metric, mesh, points) == Pose.identity()
