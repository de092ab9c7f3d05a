"""Run one frame end to end in this process, without Prefect (tests, latency, the CLI)."""

from __future__ import annotations

import time

from scenecomplete.model import RGBDFrame, SceneManifest
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import InProcessExecutor, failing_as
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.pipeline.ingest import ingest_frame
from scenecomplete.storage import ArtifactStore


def reconstruct_frame(
    frame: RGBDFrame, config: PipelineConfig, store: ArtifactStore, *, workers: int = 1
) -> SceneManifest:
    """Store the frame, run the scene graph in-process, return the committed manifest.

    ``workers`` > 1 overlaps independent objects and seeds on a thread pool. The frame's budget
    (``config.frame_budget_s``) counts from here, ingest included.

    Raises:
        BudgetExceeded: the frame ran out of its budget; its failed manifest is committed.
    """
    started_at = time.time()
    with InProcessExecutor(workers) as executor:
        with failing_as("ingest"):
            frame_ref = ingest_frame(store, frame, config.ingest)
        return reconstruct_scene(frame_ref, config, store, executor, started_at=started_at)
