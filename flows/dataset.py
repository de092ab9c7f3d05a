"""Reconstruct every scene of a dataset, in parallel, resumably.

Scenes are the unit of parallelism: each is one task (its stages cached in the artifact store),
submitted through the flow's task runner — threads on one machine, Dask for a cluster — with at
most ``max_in_flight`` live at a time, so ten thousand scenes never mean ten thousand futures.
A scene already committed with the same backends is skipped; a failing scene is recorded with
its reason and the rest go on. The flow fails, after finishing everything else, if any scene did.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from datetime import datetime, timezone

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.futures import as_completed
from prefect.states import Completed, Failed
from pydantic import BaseModel, Field

from scenecomplete.datasets import open_dataset
from scenecomplete.model import SceneManifest, SceneStatus
from scenecomplete.pipeline.config import PipelineConfig, load_pipeline_config
from scenecomplete.pipeline.export import stage_provenance
from scenecomplete.storage import ArtifactStore
from tasks.scenes import reconstruct_scene_task


class SceneOutcome(BaseModel):
    scene_id: str
    status: str = Field(description="complete, empty, failed or skipped")
    objects: int = 0
    seconds: float = 0.0
    message: str = ""


class DatasetSummary(BaseModel):
    dataset_url: str
    out_url: str
    total: int
    completed: int
    empty: int
    skipped: int
    failed: int
    seconds: float
    outcomes: list[SceneOutcome]


def is_up_to_date(manifest: SceneManifest | None, config: PipelineConfig) -> bool:
    """A committed, successful manifest produced by exactly these backends, versions and params."""
    if manifest is None or manifest.status is SceneStatus.FAILED:
        return False
    wanted = stage_provenance(config)
    return all(manifest.stages.get(stage) == provenance for stage, provenance in wanted.items())


def record_failure(store: ArtifactStore, scene_id: str, config: PipelineConfig, reason: str) -> None:
    """Write a failed manifest, unless a good result exists (a failed retry never hides it)."""
    existing = store.read_manifest(scene_id)
    if existing is not None and existing.status is not SceneStatus.FAILED:
        return
    store.commit_manifest(
        SceneManifest(
            scene_id=scene_id,
            status=SceneStatus.FAILED,
            profile=config.profile,
            stages=stage_provenance(config),
            message=reason[:4000],
        )
    )


@flow(name="reconstruct-dataset", flow_run_name="dataset-{dataset_url}")
def reconstruct_dataset(
    dataset_url: str,
    out_url: str,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    config: PipelineConfig | None = None,
    max_in_flight: int = 8,
    force: bool = False,
):
    """Reconstruct the dataset at ``dataset_url`` (any reader's layout) into ``out_url``.

    Args:
        scene_ids: a subset of the dataset's scenes (default: all).
        max_in_flight: scenes submitted but not finished, at most (bounds memory and futures).
        force: recompute scenes that are already committed and up to date.
    """
    logger = get_run_logger()
    config = config or load_pipeline_config()
    store = ArtifactStore(out_url)
    reader = open_dataset(dataset_url, layout)
    layout = reader.name
    wanted = list(scene_ids) if scene_ids is not None else reader.scene_ids()
    started = time.perf_counter()
    outcomes: dict[str, SceneOutcome] = {}
    pending = []
    for scene_id in wanted:
        if not force and is_up_to_date(store.read_manifest(scene_id), config):
            outcomes[scene_id] = SceneOutcome(scene_id=scene_id, status="skipped")
            continue
        pending.append(scene_id)
    logger.info("%d scene(s): %d up to date, %d to reconstruct", len(wanted), len(outcomes), len(pending))

    for scene_id, future, seconds in _bounded(pending, max_in_flight, lambda s: reconstruct_scene_task.submit(
        dataset_url, layout, s, config, store
    )):
        try:
            manifest: SceneManifest = future.result()
        except Exception as error:  # noqa: BLE001 - one scene's failure is recorded, not raised
            reason = f"{type(error).__name__}: {error}"
            logger.error("scene %s failed: %s", scene_id, reason)
            record_failure(store, scene_id, config, reason)
            outcomes[scene_id] = SceneOutcome(scene_id=scene_id, status="failed", seconds=seconds, message=reason)
        else:
            outcomes[scene_id] = SceneOutcome(
                scene_id=scene_id, status=manifest.status.value, objects=len(manifest.objects), seconds=seconds,
                message=manifest.message,
            )

    ordered = [outcomes[s] for s in wanted]
    summary = DatasetSummary(
        dataset_url=dataset_url,
        out_url=out_url,
        total=len(ordered),
        completed=sum(o.status == "complete" for o in ordered),
        empty=sum(o.status == "empty" for o in ordered),
        skipped=sum(o.status == "skipped" for o in ordered),
        failed=sum(o.status == "failed" for o in ordered),
        seconds=time.perf_counter() - started,
        outcomes=ordered,
    )
    _publish(summary, store)
    message = (
        f"{summary.total} scenes: {summary.completed} reconstructed, {summary.empty} empty, "
        f"{summary.skipped} already up to date, {summary.failed} failed"
    )
    if summary.failed:
        return Failed(message=message, data=summary)
    return Completed(message=message, data=summary)


def _bounded(scene_ids: Iterable[str], limit: int, submit):
    """Yield ``(scene_id, future, seconds)`` as scenes finish, never more than ``limit`` in flight."""
    queue = list(scene_ids)
    live: dict = {}
    while queue or live:
        while queue and len(live) < max(1, limit):
            scene_id = queue.pop(0)
            live[submit(scene_id)] = (scene_id, time.perf_counter())
        future = next(as_completed(list(live)))
        scene_id, submitted = live.pop(future)
        yield scene_id, future, time.perf_counter() - submitted


def _publish(summary: DatasetSummary, store: ArtifactStore) -> None:
    """The dataset table as a Prefect artifact and as JSON beside the results."""
    create_table_artifact(
        key="dataset-summary",
        table=[o.model_dump() for o in summary.outcomes],
        description=(
            f"{summary.dataset_url} → {summary.out_url}: {summary.completed} reconstructed, "
            f"{summary.skipped} skipped, {summary.failed} failed"
        ),
    )
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    store.put_json(f"runs/dataset-{stamp}.json", summary.model_dump(mode="json"))
    if summary.failed:
        failed = [o for o in summary.outcomes if o.status == "failed"]
        create_markdown_artifact(
            key="dataset-failures",
            markdown="\n".join(["| scene | reason |", "|---|---|"] + [f"| {o.scene_id} | {o.message} |" for o in failed]),
        )
