"""Scene-level tasks: reading a frame into the store, and reconstructing a whole scene."""

from __future__ import annotations

import time

from prefect import task

from scenecomplete.datasets import open_dataset
from scenecomplete.model import FrameRef, SceneManifest
from scenecomplete.pipeline.config import IngestConfig, PipelineConfig
from scenecomplete.pipeline.executor import failing_as
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.pipeline.ingest import ingest_frame
from scenecomplete.storage import ArtifactStore
from tasks.retry import retry_options
from tasks.stages import MeteredExecutor


@task(name="ingest", task_run_name="ingest-{scene_id}", **retry_options({}))
def ingest_task(
    dataset_url: str, layout: str | None, scene_id: str, store: ArtifactStore, ingest: IngestConfig
) -> FrameRef:
    """Read one frame with its dataset's reader, filter its depth, and copy it into the store by content.

    Retried like a stage: the dataset may live on the same object store as the results.
    """
    return ingest_frame(store, open_dataset(dataset_url, layout, limits=ingest.limits).read(scene_id).frame, ingest)


@task(name="reconstruct-scene", task_run_name="scene-{scene_id}", **retry_options({}))
def reconstruct_scene_task(
    dataset_url: str, layout: str | None, scene_id: str, config: PipelineConfig, store: ArtifactStore
) -> SceneManifest:
    """One scene end to end inside one task (the dataset flow's unit of parallelism).

    The stages run in-process here, each still cached in the artifact store, so a retry after a
    transient failure (a storage outage, a GPU out of memory) resumes from the last finished
    step rather than from the start. GPU stages hold a slot of the ``gpu`` concurrency limit
    while they run (see ``tasks.stages``), CPU stages none.

    The frame's budget counts from the start of this task run (not from submission: waiting in
    the runner's queue is not the frame's cost). Running out of it is not retried: a retry would
    run out again.
    """
    started_at = time.time()
    # Tagged as the CLI's are, so a failed scene's record says where it stopped.
    with failing_as("read"):
        frame = open_dataset(dataset_url, layout, limits=config.ingest.limits).read(scene_id).frame
    with failing_as("ingest"):
        frame_ref = ingest_frame(store, frame, config.ingest)
    return reconstruct_scene(frame_ref, config, store, MeteredExecutor(), started_at=started_at)
