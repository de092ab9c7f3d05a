"""The classical profile end to end on synthetic tabletop frames (no Prefect)."""

from __future__ import annotations

import logging
import uuid

import numpy as np
import pytest

from scenecomplete.model import SceneStatus
from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.backends.classical.tabletop_scenes import cluttered_scene, empty_table_scene, no_plane_scene


@pytest.fixture
def store() -> ArtifactStore:
    return ArtifactStore(f"memory://classical-{uuid.uuid4().hex}")


def test_cluttered_table_gives_one_closed_mesh_per_object(store):
    scene = cluttered_scene(np.random.default_rng(0))
    manifest = reconstruct_frame(scene.frame, load_pipeline_config(seeds=2), store)
    assert manifest.status is SceneStatus.COMPLETE
    assert len(manifest.objects) == len(scene.objects) == 4
    colours = sorted(p.colour_name for p in scene.objects)
    assert sorted(next(c for c in colours if c in o.prompt.text) for o in manifest.objects) == colours
    for placed in manifest.objects:
        assert len(placed.hypotheses) == 2
        assert all(h.watertight for h in placed.hypotheses)
        mesh = store.get_mesh(placed.mesh)
        mesh.apply_transform(placed.pose.as_matrix())
        # The object rests on the table: its lowest point is at the table plane, nothing below.
        heights = mesh.vertices @ scene.table_plane[:3] + scene.table_plane[3]
        assert heights.min() > -0.005
        assert heights.min() < 0.01


def test_empty_table_is_an_empty_result_with_a_message(store):
    manifest = reconstruct_frame(empty_table_scene(np.random.default_rng(0)).frame, load_pipeline_config(seeds=1), store)
    assert manifest.status is SceneStatus.EMPTY
    assert manifest.objects == ()
    assert "nothing stands on the table" in manifest.message
    assert store.read_manifest(manifest.scene_id) == manifest


def test_frame_without_a_table_is_reconstructed_with_a_warning(store, caplog):
    with caplog.at_level(logging.WARNING):
        manifest = reconstruct_frame(no_plane_scene(np.random.default_rng(0)).frame, load_pipeline_config(seeds=1), store)
    assert manifest.status is SceneStatus.COMPLETE
    assert len(manifest.objects) >= 1
    assert "no table plane" in manifest.message
    assert any("no table plane" in record.getMessage() for record in caplog.records)
