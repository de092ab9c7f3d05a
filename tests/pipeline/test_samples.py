"""Samples as a product: N complete scenes, weights, per-object uncertainty, and reading them back."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from scenecomplete.errors import ArtifactNotFound
from scenecomplete.pipeline.completed import load_scene
from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore
from tests.backends.classical.tabletop_scenes import cluttered_scene


@pytest.fixture(scope="module")
def sampled():
    store = ArtifactStore(f"memory://samples-{uuid.uuid4().hex}")
    scene = cluttered_scene(np.random.default_rng(0))
    config = load_pipeline_config(seeds=4, overrides={"select.samples": 5})
    return store, reconstruct_frame(scene.frame, config, store)


def test_samples_are_committed_with_the_scene(sampled):
    store, manifest = sampled
    samples = store.get_json(manifest.files["samples"])["samples"]
    assert 2 <= len(samples) <= 5
    prefix = store.version_prefix(manifest.scene_id, manifest.version)
    for k, sample in enumerate(samples):
        assert manifest.files[f"sample/{k}/scene_glb"].key == sample["scene_glb"] == f"{prefix}/samples/{k}/scene.glb"
    assert sum(s["weight"] for s in samples) == pytest.approx(1.0)
    # Sample 0 is the top-1 scene; no two samples choose the same hypotheses.
    assert {o["index"]: o["seed"] for o in samples[0]["objects"]} == {
        o.object_index: o.hypotheses[0].provenance.seed for o in manifest.objects
    }
    assert len({tuple(o["seed"] for o in s["objects"]) for s in samples}) == len(samples)
    for placed in manifest.objects:
        weights = [h.score_terms["weight"] for h in placed.hypotheses]
        assert sum(weights) == pytest.approx(1.0)
    assert "uncertainty_preview" in manifest.files
    assert all(key.startswith(prefix) for key in (ref.key for ref in manifest.files.values()))


def test_load_scene_gives_samples_and_uncertainty_without_the_layout(sampled):
    store, manifest = sampled
    scene = load_scene(store, manifest.scene_id)
    assert [s.index for s in scene.samples] == list(range(len(scene.samples)))
    top = scene.meshes()
    first = scene.samples[0].meshes()
    assert sorted(top) == sorted(first) == sorted(o.object_index for o in manifest.objects)
    for index in top:
        assert np.allclose(top[index].vertices, first[index].vertices)
        assert first[index].is_watertight
    other = scene.samples[-1].meshes()
    assert any(not np.array_equal(other[i].vertices, top[i].vertices) for i in top)
    assert set(scene.uncertainty) == set(top)
    for index, uncertainty in scene.uncertainty.items():
        assert 0.0 <= uncertainty.value <= 1.0
        grid = uncertainty.grid()
        assert grid.probability.ndim == 3 and grid.voxel > 0
        assert 0.0 <= grid.probability.min() and grid.probability.max() <= 1.0 + 1e-3
        # The grid covers the top-1 mesh: where it is, the probability is at least its weight.
        centre = top[index].centroid
        cell = np.round((centre - grid.origin) / grid.voxel).astype(int)
        assert grid.probability[tuple(np.clip(cell, 0, np.array(grid.probability.shape) - 1))] > 0.3


def test_top1_alone_writes_no_samples():
    store = ArtifactStore(f"memory://samples-{uuid.uuid4().hex}")
    manifest = reconstruct_frame(cluttered_scene(np.random.default_rng(0)).frame, load_pipeline_config(seeds=2), store)
    assert "samples" not in manifest.files
    scene = load_scene(store, manifest.scene_id)
    assert scene.samples == [] and scene.uncertainty == {}
    with pytest.raises(ArtifactNotFound, match="no committed result"):
        load_scene(store, "nothing_here")
