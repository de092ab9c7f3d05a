"""Run one frame end to end in this process, without Prefect (tests, latency, the CLI)."""

from __future__ import annotations

from scenecomplete.model import RGBDFrame, SceneManifest
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import InProcessExecutor
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.pipeline.steps import ingest_frame
from scenecomplete.storage import ArtifactStore


def reconstruct_frame(
    frame: RGBDFrame, config: PipelineConfig, store: ArtifactStore, *, workers: int = 1
) -> SceneManifest:
    """Store the frame, run the scene graph in-process, return the committed manifest.

    ``workers`` > 1 overlaps independent objects and seeds on a thread pool.
    """
    with InProcessExecutor(workers) as executor:
        return reconstruct_scene(ingest_frame(store, frame, config.ingest), config, store, executor)
