"""Reconstruct every scene of a dataset, in parallel, resumably, in shards if asked.

Scenes are the unit of parallelism: each is one task (its stages cached in the artifact store),
submitted through the flow's task runner — threads on one machine, Dask for a cluster (see
``flows.runners``) — with at most ``max_in_flight`` live at a time, so ten thousand scenes never
mean ten thousand futures. Which scenes are already up to date is decided by tasks too, over
batches of ``CHECK_BATCH`` scenes, so a large dataset's manifests are read where the scenes run,
not one by one in the flow's process. A scene already committed with the same backends is
skipped. ``shard="i/N"`` takes part i of N (by a hash of the scene id), so N runs, on as many
workers, split one dataset with no scene done twice.

The scenes go through the library's dataset loop (``scenecomplete.pipeline.dataset``), the same
one ``scenecomplete run`` uses: a failing scene, whatever it raised, gets a failed manifest
with its stage, object, seed and reason, and the rest go on. The flow fails, after finishing
everything else, if any scene did.

While it runs, a progress artifact and a live page (counts, failures, thumbnails) follow the
scenes as they finish (``flows.report``); at the end come the dataset table (compute time, wall
time and queue time apart, tries, the stages computed), the failures table, a per-stage account,
and the same summary as JSON under ``runs/`` in the store.
"""

from __future__ import annotations

import functools
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from prefect import flow, get_run_logger
from prefect.futures import PrefectFuture, as_completed
from prefect.states import Completed, Failed, State
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from flows.params import PipelineChoice, resolve_config
from flows.report import LiveReport, publish, stage_markdown
from flows.runs import dataset_run_name, resumed_run
from flows.storage import run_storage
from scenecomplete.datasets import open_dataset
from scenecomplete.model import SceneFailure, SceneManifest
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.dataset import SceneResult, Shard, failure_line, failure_reason, run_scenes, store_recorder
from scenecomplete.pipeline.table import calls_per_scene
from scenecomplete.storage import ArtifactStore
from tasks.retry import retry_options
from tasks.scenes import (
    WORK_ATTRIBUTE,
    SceneCheck,
    SceneWork,
    StepWork,
    changed_stages,
    check_scenes_task,
    is_up_to_date,
    read_manifests,
    reconstruct_scene_task,
)

__all__ = [
    "DatasetSummary", "SceneOutcome", "StageCount", "bounded", "changed_stages", "is_up_to_date", "publish",
    "reconstruct_dataset", "run_dataset", "stage_markdown", "summary_state",
]  # fmt: skip

CHECK_BATCH = 250
"""Scenes whose manifests one check task reads."""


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
    compute_seconds: float = Field(default=0.0, description="Step compute this run, failed tries included.")
    failed_attempt_seconds: float = Field(default=0.0, description="The part of it computed in tries that failed.")
    run_seconds: float = Field(default=0.0, description="Wall time inside the scene task, retries and backoff included.")
    wall_seconds: float = Field(default=0.0, description="Wall time from submission to result (queue wait included).")
    attempts: int = Field(default=0, description="Tries of the scene task (0: not run, up to date).")
    message: str = ""
    stages: dict[str, StageCount] = Field(
        default_factory=dict, description="Per stage, this run (empty for a scene skipped as up to date)."
    )
    changed: list[str] = Field(
        default_factory=list, description="Stages whose backend, version or params differ from the committed result."
    )
    preview: str = Field(default="", description="URL of the preview image.")
    preview_key: str = Field(default="", description="Store key of the preview image.")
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
    seconds: float = Field(description="Wall time of the run.")
    compute_seconds: float = Field(default=0.0, description="Step compute, summed over scenes, failed tries included.")
    failed_attempt_seconds: float = Field(default=0.0, description="The part of it computed in tries that failed.")
    shard: str = Field(default="0/1", description="The part of the dataset this run took.")
    resumes: str = Field(default="", description="The earlier run, of the same dataset and output, this one resumes.")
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


@flow(name="reconstruct-dataset", flow_run_name=dataset_run_name, task_runner=ThreadPoolTaskRunner(max_workers=4))
def reconstruct_dataset(
    dataset_url: str,
    out_url: str,
    layout: str | None = None,
    scene_ids: list[str] | None = None,
    config: PipelineConfig | PipelineChoice | None = None,
    max_in_flight: int = 8,
    force: bool = False,
    storage_block: str | None = None,
    shard: str | None = None,
) -> State:
    """Reconstruct the dataset at ``dataset_url`` (any reader's layout) into ``out_url``.

    Args:
        scene_ids: a subset of the dataset's scenes (default: all).
        config: the pipeline, resolved, or by profile and overrides (default: classical).
        max_in_flight: scenes submitted but not finished, at most (bounds memory and futures).
        force: recompute scenes that are already committed and up to date.
        storage_block: name of an ``S3Storage`` block holding the S3 server and credentials, for
            the results and an ``s3://`` dataset alike (default: the environment's AWS variables).
        shard: ``"i/N"``: only part i of N of the scenes (default: all of them).
    """
    with run_storage(out_url, storage_block) as store:
        summary = run_dataset(
            dataset_url, store, resolve_config(config), layout=layout, scene_ids=scene_ids,
            max_in_flight=max_in_flight, force=force, shard=shard,
        )
        publish(summary, store, "dataset")
    return summary_state(summary)


def summary_state(summary: DatasetSummary, message: str | None = None) -> State:
    """Completed with the summary as data, or Failed (still with it) when any scene failed."""
    if summary.failed:
        return Failed(message=message or summary.message(), data=summary)
    return Completed(message=message or summary.message(), data=summary)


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
    shard: str | None = None,
    kind: str = "dataset",
) -> DatasetSummary:
    """Reconstruct what is not up to date; called inside a flow (its task runner runs the scenes)."""
    logger = get_run_logger()
    part = Shard.parse(shard)
    reader = open_dataset(dataset_url, layout)
    layout = reader.name
    wanted = part.select(list(scene_ids) if scene_ids is not None else reader.scene_ids())
    started = time.perf_counter()
    resumes = resumed_run()
    if resumes:
        logger.info("resuming %s", resumes)
    live = LiveReport(kind, f"{dataset_url} → {store.url}" + (f" (shard {part})" if part.count > 1 else ""), len(wanted), store)
    outcomes: dict[str, SceneOutcome] = {}
    totals = {stage: StageCount() for stage in steps.stage_names()}
    pending: list[str] = []
    changed: dict[str, list[str]] = {}
    for check in [] if force else check_up_to_date(store, wanted, config, max_in_flight):
        if check.up_to_date:
            outcomes[check.scene_id] = _skipped(store, check, totals)
            live.add(outcomes[check.scene_id])
        elif check.status and check.status != "failed":
            changed[check.scene_id] = check.changed
    pending = [s for s in wanted if s not in outcomes]
    logger.info("%d scene(s)%s: %d up to date, %d to reconstruct", len(wanted),
                f" (shard {part})" if part.count > 1 else "", len(outcomes), len(pending))

    def finish(result: SceneResult, work: SceneWork | None, failed_work: dict | None, wall: float) -> None:
        outcome = _finished_outcome(store, result, work, failed_work, wall)
        outcome.changed = changed.get(result.scene_id, [])
        for stage, count in outcome.stages.items():
            totals[stage] = totals.get(stage, StageCount()) + count
        outcomes[result.scene_id] = outcome
        live.add(outcome)

    run_pending(dataset_url, layout, pending, config, store, max_in_flight, finish)
    live.flush()
    ordered = [outcomes[s] for s in wanted]
    return DatasetSummary(
        dataset_url=dataset_url,
        out_url=store.url,
        total=len(ordered),
        completed=sum(o.status == "complete" for o in ordered),
        empty=sum(o.status == "empty" for o in ordered),
        skipped=sum(o.status == "skipped" for o in ordered),
        failed=sum(o.status == "failed" for o in ordered),
        seconds=time.perf_counter() - started,
        compute_seconds=sum(o.compute_seconds for o in ordered),
        failed_attempt_seconds=sum(o.failed_attempt_seconds for o in ordered),
        shard=str(part),
        resumes=resumes,
        stages=totals,
        outcomes=ordered,
    )


def check_up_to_date(
    store: ArtifactStore, scene_ids: list[str], config: PipelineConfig, max_in_flight: int
) -> Iterator[SceneCheck]:
    """Every scene's check, from batches of ``CHECK_BATCH`` read by tasks (a few at a time)."""
    batches = [scene_ids[i : i + CHECK_BATCH] for i in range(0, len(scene_ids), CHECK_BATCH)]
    check = check_scenes_task.with_options(**retry_options())

    def submit(index: int) -> PrefectFuture:
        batch = batches[index]
        return check.submit(store, batch, config, first=batch[0], more=len(batch) - 1)

    for _, future, _ in bounded(range(len(batches)), max(2, max_in_flight // 2), submit):
        yield from future.result()


def run_pending(
    dataset_url: str,
    layout: str,
    pending: list[str],
    config: PipelineConfig,
    store: ArtifactStore,
    max_in_flight: int,
    finish: Callable[[SceneResult, SceneWork | None, dict | None, float], None],
) -> None:
    """Run the scene tasks; ``finish`` gets each scene's result as it ends (nothing is kept here)."""
    logger = get_run_logger()
    scene_task = reconstruct_scene_task.with_options(**retry_options())
    works: dict[str, SceneWork] = {}
    failed_work: dict[str, dict] = {}
    walls: dict[str, float] = {}

    def submit(scene_id: str) -> PrefectFuture:
        return scene_task.submit(dataset_url, layout, scene_id, config, store)

    def attempt(scene_id: str, future: PrefectFuture) -> SceneManifest:
        try:
            work: SceneWork = future.result()
        except Exception as error:
            failed_work[scene_id] = getattr(error, WORK_ATTRIBUTE, None) or {}
            raise
        works[scene_id] = work
        return work.manifest

    def finished() -> Iterator[tuple[str, Callable[[], SceneManifest]]]:
        for scene_id, future, took in bounded(pending, max_in_flight, submit):
            walls[scene_id] = took
            yield scene_id, functools.partial(attempt, scene_id, future)

    def on_result(result: SceneResult) -> None:
        if result.failure is not None:
            logger.error("%s", failure_line(result.scene_id, result.failure))
        scene_id = result.scene_id
        finish(result, works.pop(scene_id, None), failed_work.pop(scene_id, None), walls.pop(scene_id, 0.0))

    # The library's loop and failure rule, as `scenecomplete run` uses them; the scenes finish here
    # in whatever order the task runner completes them, and none is held once reported.
    run_scenes(finished(), store_recorder(store, config), scene_ids=pending, on_result=on_result, keep_values=False)


def stage_counts(manifest: SceneManifest, extra: dict[str, StepWork] | None = None) -> dict[str, StageCount]:
    """Per stage: the step calls this scene's graph made, and those it computed (from the timings),
    plus ``extra`` (work of tries that failed before the one that committed)."""
    totals = calls_per_scene(steps.STEPS, sum(len(placed.hypotheses) for placed in manifest.objects))
    timings = {t.stage: t for t in manifest.timings}
    extra = extra or {}
    counts = {}
    for stage in steps.stage_names():
        if not (totals[stage] or stage in timings or stage in extra):
            continue
        counts[stage] = StageCount(
            computed=(timings[stage].calls if stage in timings else 0) + (extra[stage].calls if stage in extra else 0),
            total=totals[stage],
            seconds=(timings[stage].seconds if stage in timings else 0.0) + (extra[stage].seconds if stage in extra else 0.0),
        )
    return counts


def bounded(items: Iterable[Any], limit: int, submit: Callable[[Any], PrefectFuture]) -> Iterator[tuple[Any, PrefectFuture, float]]:
    """Yield ``(item, future, seconds)`` as items finish, never more than ``limit`` in flight."""
    queue = deque(items)
    live: dict = {}
    while queue or live:
        while queue and len(live) < max(1, limit):
            item = queue.popleft()
            live[submit(item)] = (item, time.perf_counter())
        future = next(as_completed(list(live)))
        item, submitted = live.pop(future)
        yield item, future, time.perf_counter() - submitted


def _read_manifests(store: ArtifactStore, scene_ids: list[str], logger: Any) -> dict[str, SceneManifest | None]:
    """Committed manifests, read in this process (an evaluation's scoring-only pass)."""
    return read_manifests(store, scene_ids, logger)


def _skipped(store: ArtifactStore, check: SceneCheck, totals: dict[str, StageCount]) -> SceneOutcome:
    needed = calls_per_scene(steps.STEPS, check.hypotheses)
    for stage, calls in needed.items():
        if calls:
            totals[stage] = totals.get(stage, StageCount()) + StageCount(total=calls)
    return SceneOutcome(
        scene_id=check.scene_id, status="skipped", objects=check.objects, message=check.message,
        preview=store.uri(check.preview) if check.preview else "", preview_key=check.preview,
    )


def _finished_outcome(
    store: ArtifactStore, result: SceneResult, work: SceneWork | None, failed_work: dict | None, wall: float
) -> SceneOutcome:
    if result.failure is not None:
        spent = {s: StepWork(**w) for s, w in (failed_work or {}).get("work", {}).items()}
        return SceneOutcome(
            scene_id=result.scene_id, status="failed", wall_seconds=wall, run_seconds=result.seconds,
            attempts=(failed_work or {}).get("attempts", 1), message=failure_reason(result.failure),
            failure=result.failure, record=result.record,
            compute_seconds=sum(w.seconds for w in spent.values()),
            failed_attempt_seconds=sum(w.seconds for w in spent.values()),
            stages={s: StageCount(computed=w.calls, seconds=w.seconds) for s, w in spent.items()},
        )
    manifest = work.manifest if work is not None else result.manifest
    assert manifest is not None  # a scene that did not fail returned its manifest
    extra = work.failed_attempts if work is not None else {}
    stages = stage_counts(manifest, extra)
    preview = manifest.files.get("preview")
    return SceneOutcome(
        scene_id=manifest.scene_id, status=result.status, objects=len(manifest.objects),
        wall_seconds=wall, run_seconds=work.run_seconds if work is not None else result.seconds,
        attempts=work.attempts if work is not None else 1,
        compute_seconds=sum(c.seconds for c in stages.values()),
        failed_attempt_seconds=sum(w.seconds for w in extra.values()),
        message=manifest.message, stages=stages,
        preview=store.uri(preview.key) if preview is not None else "", preview_key=preview.key if preview is not None else "",
    )


def committed_outcome(store: ArtifactStore, manifest: SceneManifest, status: str) -> SceneOutcome:
    """A committed scene as it stands, computing nothing (an evaluation's scoring-only pass)."""
    preview = manifest.files.get("preview")
    return SceneOutcome(
        scene_id=manifest.scene_id, status=status, objects=len(manifest.objects), message=manifest.message,
        preview=store.uri(preview.key) if preview is not None else "", preview_key=preview.key if preview is not None else "",
    )
