"""A mixed profile: the foundation segmenter (tiny random models) feeding the classical stages."""

from __future__ import annotations

import uuid

from scenecomplete.model import SceneStatus
from scenecomplete.pipeline.config import load_pipeline_config
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.storage import ArtifactStore


def test_foundation_segment_with_classical_generate(tabletop_frame, tiny_grounding_dino_dir, tiny_sam2_dir):
    config = load_pipeline_config(
        "classical",
        seeds=1,
        overrides={
            "segment.backend": "grounded_sam2",
            "segment.grounding_dino_dir": str(tiny_grounding_dino_dir),
            "segment.sam2_dir": str(tiny_sam2_dir),
            "segment.device": "cpu",
            # Random weights score every box low: keep them all, the wiring is under test.
            "segment.box_threshold": 0.0,
            "segment.text_threshold": 0.0,
            "segment.max_detections": 2,
        },
    )
    assert config.profile == "custom"
    store = ArtifactStore(f"memory://mixed-{uuid.uuid4().hex}")
    manifest = reconstruct_frame(tabletop_frame, config, store)
    assert manifest.stages["segment"].backend == "grounded_sam2"
    assert manifest.stages["generate"].backend == "classical"
    assert manifest.status in (SceneStatus.COMPLETE, SceneStatus.EMPTY)
    for placed in manifest.objects:
        assert store.get_mesh(placed.mesh).is_watertight
    assert store.read_manifest(manifest.scene_id) == manifest
