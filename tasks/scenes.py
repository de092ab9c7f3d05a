"""Scene-level tasks: reading a frame into the store, and reconstructing a whole scene."""

from __future__ import annotations

from prefect import task

from scenecomplete.datasets import open_dataset
from scenecomplete.model import FrameRef, SceneManifest
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.runner import reconstruct_frame
from scenecomplete.pipeline.steps import ingest_frame
from scenecomplete.storage import ArtifactStore
from tasks.retry import RETRIES, RETRY_DELAYS, RETRY_JITTER, retry_if_transient


@task(
    name="ingest",
    task_run_name="ingest-{scene_id}",
    retries=RETRIES,
    retry_delay_seconds=RETRY_DELAYS,
    retry_jitter_factor=RETRY_JITTER,
    retry_condition_fn=retry_if_transient,
)
def ingest_task(dataset_url: str, layout: str | None, scene_id: str, store: ArtifactStore) -> FrameRef:
    """Read one frame with its dataset's reader and copy it into the store by content."""
    return ingest_frame(store, open_dataset(dataset_url, layout).read(scene_id).frame)


@task(
    name="reconstruct-scene",
    task_run_name="scene-{scene_id}",
    retries=RETRIES,
    retry_delay_seconds=RETRY_DELAYS,
    retry_jitter_factor=RETRY_JITTER,
    retry_condition_fn=retry_if_transient,
)
def reconstruct_scene_task(
    dataset_url: str, layout: str | None, scene_id: str, config: PipelineConfig, store: ArtifactStore
) -> SceneManifest:
    """One scene end to end inside one task (the dataset flow's unit of parallelism).

    The stages run in-process here, each still cached in the artifact store, so a retry after a
    transient failure resumes from the last finished step.
    """
    frame = open_dataset(dataset_url, layout).read(scene_id).frame
    return reconstruct_frame(frame, config, store)
