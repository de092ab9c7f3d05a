"""Reconstruct every scene of a dataset, in parallel, resumably.

Scenes are the unit of parallelism: each is one task (its stages cached in the artifact store),
submitted through the flow's task runner — threads on one machine, Dask for a cluster (see
``flows.runners``) — with at most ``max_in_flight`` live at a time, so ten thousand scenes never
mean ten thousand futures. A scene already committed with the same backends is skipped. The
scenes go through the library's dataset loop (``scenecomplete.pipeline.dataset``), the same
one ``scenecomplete run`` uses: a failing scene, whatever it raised, gets a failed manifest
with its stage, object, seed and reason, and the rest go on. The flow fails, after finishing
everything else, if any scene did.

Every run leaves a table artifact (scene, status, objects, time, the stages it computed, a link
to the preview), a per-stage account of what was computed against what the scenes needed, and
the same summary as JSON under ``runs/`` in the store.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.futures import PrefectFuture, as_completed
from prefect.states import Completed, Failed, State
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from flows.params import PipelineChoice, resolve_config
from flows.storage import open_store
from scenecomplete.datasets import open_dataset
from scenecomplete.errors import ArtifactCorrupted
from scenecomplete.model import SceneFailure, SceneManifest, SceneStatus
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.dataset import failure_line, failure_reason, run_scenes, store_recorder
from scenecomplete.pipeline.export import stage_provenance
from scenecomplete.pipeline.table import calls_per_scene
from scenecomplete.storage import ArtifactStore
from tasks.retry import retry_options
from tasks.scenes import reconstruct_scene_task


class StageCount(BaseModel):
    """One stage's work: step calls computed this run, step calls the scene needs, compute seconds."""

    computed: int = 0
    total: int = 0
    seconds: float = 0.0

    def __add__(self, other: StageCount) -> StageCount:
        return StageCount(
            computed=self.computed + other.computed,
            total=self.total + other.total,
            seconds=self.seconds + other.seconds,
        )


class SceneOutcome(BaseModel):
    scene_id: str
    status: str = Field(description="complete, empty, failed or skipped")
    objects: int = 0
    seconds: float = Field(default=0.0, description="Wall time from submission to result.")
    message: str = ""
    stages: dict[str, StageCount] = Field(default_factory=dict, description="Per stage, this run.")
    changed: list[str] = Field(
        default_factory=list, description="Stages whose backend, version or params differ from the committed result."
    )
    preview: str = Field(default="", description="URL of the preview image.")
    failure: SceneFailure | None = Field(default=None, description="A failed scene's stage, object, seed and error.")
    record: str = Field(default="", description="URL of a failed scene's manifest ('' when a good result was kept).")


class DatasetSummary(BaseModel):
    dataset_url: str
    out_url: str
    total: int
    completed: int
    empty: int
    skipped: int
    failed: int
    seconds: float
    stages: dict[str, StageCount] = Field(default_factory=dict, description="Per stage, summed over scenes.")
    outcomes: list[SceneOutcome]

    @property
    def computed_fraction(self) -> float:
        """Step calls computed over step calls needed (1.0: a full run; 0.0: nothing recomputed)."""
        total = sum(c.total for c in self.stages.values())
        return sum(c.computed for c in self.stages.values()) / total if total else 0.0

    def message(self) -> str:
        return (
            f"{self.total} scenes: {self.completed} reconstructed, {self.empty} empty, "
            f"{self.skipped} already up to date, {self.failed} failed"
        )


# ---------------------------------------------------------------------------- the flow


@flow(
    name="reconstruct-dataset",
    flow_run_name="dataset-{dataset_url}",
    task_runner=ThreadPoolTaskRunner(max_workers=4),
)
def reconstruct_dataset(
    dataset_url: str,
    out_url: str,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    config: PipelineConfig | PipelineChoice | None = None,
    max_in_flight: int = 8,
    force: bool = False,
    storage_block: str | None = None,
) -> State:
    """Reconstruct the dataset at ``dataset_url`` (any reader's layout) into ``out_url``.

    Args:
        scene_ids: a subset of the dataset's scenes (default: all).
        config: the pipeline, resolved, or by profile and overrides (default: classical).
        max_in_flight: scenes submitted but not finished, at most (bounds memory and futures).
        force: recompute scenes that are already committed and up to date.
        storage_block: name of an ``S3Storage`` block holding the store's credentials
            (default: the environment's AWS variables, for ``s3://`` stores).
    """
    store = open_store(out_url, storage_block)
    summary = run_dataset(
        dataset_url, store, resolve_config(config), layout=layout, scene_ids=scene_ids,
        max_in_flight=max_in_flight, force=force,
    )
    publish(summary, store, "dataset")
    return summary_state(summary)


def summary_state(summary: DatasetSummary) -> State:
    """Completed with the summary as data, or Failed (still with it) when any scene failed."""
    if summary.failed:
        return Failed(message=summary.message(), data=summary)
    return Completed(message=summary.message(), data=summary)


# ---------------------------------------------------------------------------- the work


def run_dataset(
    dataset_url: str,
    store: ArtifactStore,
    config: PipelineConfig,
    *,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    max_in_flight: int = 8,
    force: bool = False,
) -> DatasetSummary:
    """Reconstruct what is not up to date; called inside a flow (its task runner runs the scenes)."""
    logger = get_run_logger()
    reader = open_dataset(dataset_url, layout)
    layout = reader.name
    wanted = list(scene_ids) if scene_ids is not None else reader.scene_ids()
    started = time.perf_counter()
    outcomes: dict[str, SceneOutcome] = {}
    pending = []
    changed: dict[str, list[str]] = {}
    committed = _read_manifests(store, [] if force else wanted, logger)
    for scene_id in wanted:
        manifest = committed.get(scene_id)
        if is_up_to_date(manifest, config):
            outcomes[scene_id] = _outcome(store, manifest, "skipped", computed=False)
            continue
        pending.append(scene_id)
        if manifest is not None and manifest.status is not SceneStatus.FAILED:
            changed[scene_id] = changed_stages(manifest, config)
    logger.info("%d scene(s): %d up to date, %d to reconstruct", len(wanted), len(outcomes), len(pending))

    scene_task = reconstruct_scene_task.with_options(**retry_options())

    def submit(s: str) -> Any:
        return scene_task.submit(dataset_url, layout, s, config, store)

    seconds: dict[str, float] = {}

    def finished() -> Iterator[tuple[str, Callable[[], SceneManifest]]]:
        for scene_id, future, took in bounded(pending, max_in_flight, submit):
            seconds[scene_id] = took
            yield scene_id, future.result

    # The library's loop and failure rule, as `scenecomplete run` uses them; the scenes finish here
    # in whatever order the task runner completes them.
    for result in run_scenes(finished(), store_recorder(store, config), scene_ids=pending).results:
        scene_id = result.scene_id
        if result.failure is not None:
            logger.error("%s", failure_line(scene_id, result.failure))
            outcomes[scene_id] = SceneOutcome(
                scene_id=scene_id, status="failed", seconds=seconds[scene_id], message=failure_reason(result.failure),
                failure=result.failure, record=result.record,
            )
        else:
            outcomes[scene_id] = _outcome(store, result.manifest, result.status, computed=True, seconds=seconds[scene_id])
        outcomes[scene_id] = outcomes[scene_id].model_copy(update={"changed": changed.get(scene_id, [])})

    ordered = [outcomes[s] for s in wanted]
    stages = {stage: StageCount() for stage in steps.stage_names()}
    for outcome in ordered:
        for stage, count in outcome.stages.items():
            stages[stage] = stages[stage] + count
    return DatasetSummary(
        dataset_url=dataset_url,
        out_url=store.url,
        total=len(ordered),
        completed=sum(o.status == "complete" for o in ordered),
        empty=sum(o.status == "empty" for o in ordered),
        skipped=sum(o.status == "skipped" for o in ordered),
        failed=sum(o.status == "failed" for o in ordered),
        seconds=time.perf_counter() - started,
        stages=stages,
        outcomes=ordered,
    )


def is_up_to_date(manifest: SceneManifest | None, config: PipelineConfig) -> bool:
    """A committed, successful manifest produced by exactly these backends, versions and params."""
    if manifest is None or manifest.status is SceneStatus.FAILED:
        return False
    wanted = stage_provenance(config)
    return all(manifest.stages.get(stage) == provenance for stage, provenance in wanted.items())


def changed_stages(manifest: SceneManifest, config: PipelineConfig) -> list[str]:
    """Stages whose backend, version or parameters differ between a committed manifest and ``config``."""
    wanted = stage_provenance(config)
    return [stage for stage in steps.stage_names() if manifest.stages.get(stage) != wanted[stage]]


def stage_counts(manifest: SceneManifest, computed: bool = True) -> dict[str, StageCount]:
    """Per stage: the step calls this scene's graph made, and those it computed (from the timings).

    ``computed=False`` (a scene skipped as up to date) counts the calls with none computed.
    """
    totals = calls_per_scene(steps.STEPS, sum(len(placed.hypotheses) for placed in manifest.objects))
    timings = {t.stage: t for t in manifest.timings} if computed else {}
    return {
        stage: StageCount(
            computed=timings[stage].calls if stage in timings else 0,
            total=totals[stage],
            seconds=timings[stage].seconds if stage in timings else 0.0,
        )
        for stage in steps.stage_names()
        if totals[stage] or stage in timings
    }


def bounded(
    scene_ids: Iterable[str], limit: int, submit: Callable[[str], PrefectFuture]
) -> Iterator[tuple[str, PrefectFuture, float]]:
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


def _read_manifests(
    store: ArtifactStore, scene_ids: list[str], logger: logging.Logger | logging.LoggerAdapter
) -> dict[str, SceneManifest | None]:
    """Committed manifests, read a few at a time (an object store answers each in tens of ms).

    An unreadable manifest counts as none, with a warning: that scene is reconstructed again
    (its commit replaces the manifest) and the rest of the dataset goes on.
    """
    if not scene_ids:
        return {}

    def read(scene_id: str) -> SceneManifest | ArtifactCorrupted | None:
        try:
            return store.read_manifest(scene_id)
        except ArtifactCorrupted as error:
            return error

    with ThreadPoolExecutor(max_workers=8) as pool:
        found = dict(zip(scene_ids, pool.map(read, scene_ids)))
    for scene_id, value in found.items():
        if isinstance(value, ArtifactCorrupted):
            logger.warning("scene %s: %s; treating it as not reconstructed", scene_id, value)
            found[scene_id] = None
    return found  # type: ignore[return-value]


def _outcome(
    store: ArtifactStore, manifest: SceneManifest, status: str, *, computed: bool, seconds: float = 0.0
) -> SceneOutcome:
    preview = manifest.files.get("preview")
    return SceneOutcome(
        scene_id=manifest.scene_id,
        status=status,
        objects=len(manifest.objects),
        seconds=seconds,
        message=manifest.message,
        stages=stage_counts(manifest, computed),
        preview=store.uri(preview.key) if preview is not None else "",
    )


# ---------------------------------------------------------------------------- reporting


def publish(
    summary: DatasetSummary,
    store: ArtifactStore,
    kind: str,
    metrics: Mapping[str, Mapping[str, Any]] | None = None,
    document: Mapping[str, Any] | None = None,
) -> str:
    """The dataset table and stage account as Prefect artifacts, and the summary as JSON in the store.

    Args:
        kind: names the artifacts (``<kind>-summary``, ``<kind>-stages``) and the JSON file.
        metrics: per scene id, extra columns (an evaluation's scores).
        document: extra entries of the JSON file.

    Returns:
        The URL of the JSON summary.
    """
    metrics = metrics or {}
    create_table_artifact(
        key=f"{kind}-summary",
        table=[_row(outcome, metrics.get(outcome.scene_id, {})) for outcome in summary.outcomes],
        description=f"{summary.dataset_url} → {summary.out_url}: {summary.message()}",
    )
    create_markdown_artifact(key=f"{kind}-stages", markdown=stage_markdown(summary), description="Work per stage")
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    key = f"runs/{kind}-{stamp}.json"
    store.put_json(key, {**summary.model_dump(mode="json"), **dict(document or {})})
    return store.uri(key)


def stage_markdown(summary: DatasetSummary) -> str:
    lines = [
        f"# {summary.message()}",
        "",
        (
            f"{summary.seconds:.1f} s wall; {100 * summary.computed_fraction:.1f}% of the step calls the scenes "
            "need were computed in this run (the rest were read from the artifact store or skipped)."
        ),
        "",
        "| stage | computed | needed | compute seconds |",
        "|---|---|---|---|",
    ]
    lines += [f"| {s} | {c.computed} | {c.total} | {c.seconds:.2f} |" for s, c in summary.stages.items() if c.total or c.computed]
    failed = [o for o in summary.outcomes if o.status == "failed"]
    if failed:
        lines += ["", "## Failed scenes", "", "| scene | reason |", "|---|---|"]
        lines += [f"| {o.scene_id} | {o.message.replace('|', '/')} |" for o in failed]
    previews = [o for o in summary.outcomes if o.preview]
    if previews:
        lines += ["", "## Previews", ""] + [f"- {o.scene_id}: [{o.preview}]({o.preview})" for o in previews[:200]]
    return "\n".join(lines)


def _row(outcome: SceneOutcome, extra: Mapping[str, Any]) -> dict[str, Any]:
    computed = ", ".join(f"{s} {c.computed}" for s, c in outcome.stages.items() if c.computed)
    row: dict[str, Any] = {
        "scene": outcome.scene_id,
        "status": outcome.status,
        "objects": outcome.objects,
        "seconds": round(outcome.seconds, 2),
        **{f"{s}_s": round(outcome.stages.get(s, StageCount()).seconds, 2) for s in steps.stage_names()},
        "computed": computed or "-",
        **extra,
        "preview": outcome.preview,
        "message": outcome.message,
    }
    return row
