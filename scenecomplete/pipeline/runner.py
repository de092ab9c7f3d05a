"""Run one frame end to end in this process, without Prefect (tests, latency, the CLI)."""

from __future__ import annotations

from scenecomplete.model import RGBDFrame, SceneManifest
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import InProcessExecutor
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.pipeline.steps import ingest_frame
from scenecomplete.storage import ArtifactStore


def reconstruct_frame(frame: RGBDFrame, config: PipelineConfig, store: ArtifactStore) -> SceneManifest:
    """Store the frame, run the scene graph in-process, return the committed manifest."""
    return reconstruct_scene(ingest_frame(store, frame), config, store, InProcessExecutor())
