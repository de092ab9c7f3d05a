"""Scene-level tasks: checking which scenes are up to date, reading a frame into the store, and
reconstructing a whole scene.

The up-to-date check runs as tasks over batches of scenes (:func:`check_scenes_task`), not as a
loop in the flow's process: on a cluster the batches spread over its workers like scenes do,
and the flow holds one small record per scene, never the manifests.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.context import TaskRunContext
from pydantic import BaseModel, Field

from scenecomplete.datasets import DatasetReader, open_dataset
from scenecomplete.datasets.limits import FrameLimits
from scenecomplete.errors import ArtifactCorrupted, InputError
from scenecomplete.model import FrameRef, SceneManifest, SceneStatus
from scenecomplete.pipeline import steps
from scenecomplete.pipeline.config import IngestConfig, PipelineConfig
from scenecomplete.pipeline.executor import failing_as
from scenecomplete.pipeline.export import stage_provenance
from scenecomplete.pipeline.graph import reconstruct_scene
from scenecomplete.pipeline.ingest import ingest_frame
from scenecomplete.storage import ArtifactStore
from scenecomplete.storage.s3 import s3_options_scope
from tasks.retry import RETRIES, is_transient, retry_options
from tasks.stages import MeteredExecutor

MANIFEST_READERS = 16
"""Manifests read at once by one check task (an object store answers each in tens of ms)."""


# ---------------------------------------------------------------------------- up-to-date checks


class SceneCheck(BaseModel):
    """What the committed manifest of one scene says about this run (small: no manifest kept)."""

    scene_id: str
    up_to_date: bool = False
    status: str = Field(default="", description="The committed manifest's status ('' when there is none).")
    changed: list[str] = Field(default_factory=list, description="Stages whose provenance differs from the config.")
    objects: int = 0
    hypotheses: int = 0
    message: str = ""
    preview: str = Field(default="", description="Store key of the committed preview.")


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


def read_manifests(
    store: ArtifactStore, scene_ids: Sequence[str], logger: logging.Logger | logging.LoggerAdapter
) -> dict[str, SceneManifest | None]:
    """Committed manifests, read a few at a time.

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

    with ThreadPoolExecutor(max_workers=MANIFEST_READERS) as pool:
        found = dict(zip(scene_ids, pool.map(read, scene_ids), strict=True))
    for scene_id, value in found.items():
        if isinstance(value, ArtifactCorrupted):
            logger.warning("scene %s: %s; treating it as not reconstructed", scene_id, value)
            found[scene_id] = None
    return found  # type: ignore[return-value]


def check_scene(scene_id: str, manifest: SceneManifest | None, config: PipelineConfig) -> SceneCheck:
    if manifest is None:
        return SceneCheck(scene_id=scene_id)
    preview = manifest.files.get("preview")
    failed = manifest.status is SceneStatus.FAILED
    return SceneCheck(
        scene_id=scene_id,
        up_to_date=is_up_to_date(manifest, config),
        status=manifest.status.value,
        changed=[] if failed else changed_stages(manifest, config),
        objects=len(manifest.objects),
        hypotheses=sum(len(placed.hypotheses) for placed in manifest.objects),
        message=manifest.message,
        preview=preview.key if preview is not None else "",
    )


# No Prefect cache for either: the artifact store is the cache, and hashing a PipelineConfig into
# a cache key cost ~65 ms a scene (a cheap scene's compute is ~100 ms).
@task(name="check-scenes", task_run_name="check-{first}-and-{more}-more", cache_policy=NO_CACHE, **retry_options({}))
def check_scenes_task(
    store: ArtifactStore, scene_ids: list[str], config: PipelineConfig, first: str = "", more: int = 0
) -> list[SceneCheck]:
    """Which of a batch of scenes are up to date with ``config`` (``first``/``more`` only name the run).

    Retried on storage errors, like a stage: the manifests live in the same store.
    """
    from prefect import get_run_logger

    with s3_options_scope(store.s3_options):
        manifests = read_manifests(store, scene_ids, get_run_logger())
    return [check_scene(scene_id, manifests[scene_id], config) for scene_id in scene_ids]


# ---------------------------------------------------------------------------- one scene


READERS = 8
_readers: OrderedDict[tuple[str, str | None, str, str], DatasetReader] = OrderedDict()
_readers_lock = threading.Lock()


def dataset_reader(dataset_url: str, layout: str | None, limits: FrameLimits, s3: Mapping[str, Any] | None) -> DatasetReader:
    """The dataset's reader, opened once per process (and per limits and S3 settings).

    A reader lists the dataset's scenes on its first read; opening one per scene task would list
    a 10,000-scene dataset 10,000 times. Here each process (the flow's, each Dask worker) lists it
    once; a scene added since is found by :func:`read_frame`, which reopens on a miss.
    """
    key = (dataset_url, layout, limits.model_dump_json(), json.dumps(dict(s3 or {}), sort_keys=True, default=str))
    with _readers_lock:
        if key in _readers:
            _readers.move_to_end(key)
            return _readers[key]
    with s3_options_scope(s3):
        reader = open_dataset(dataset_url, layout, limits=limits)
    with _readers_lock:
        _readers[key] = reader
        while len(_readers) > READERS:
            _readers.popitem(last=False)
    return reader


def read_frame(dataset_url: str, layout: str | None, scene_id: str, limits: FrameLimits, s3: Mapping[str, Any] | None) -> Any:
    """One scene's sample, from the process's reader; a reader whose listing predates the scene is
    replaced once."""
    reader = dataset_reader(dataset_url, layout, limits, s3)
    with s3_options_scope(s3):
        try:
            return reader.read(scene_id)
        except InputError:
            if scene_id in reader.scene_ids():
                raise  # the scene is there and its files are wrong: the error stands
    with _readers_lock:
        for key in [k for k, v in _readers.items() if v is reader]:
            del _readers[key]
    fresh = dataset_reader(dataset_url, layout, limits, s3)
    with s3_options_scope(s3):
        return fresh.read(scene_id)


class StepWork(BaseModel):
    """Step calls computed and their compute seconds."""

    calls: int = 0
    seconds: float = 0.0


class SceneWork(BaseModel):
    """A scene task's result: the manifest it committed, and what its attempts cost."""

    manifest: SceneManifest
    attempts: int = Field(default=1, description="Tries of the task, the last one included.")
    run_seconds: float = Field(default=0.0, description="Wall time inside the task, from its first try to its end.")
    failed_attempts: dict[str, StepWork] = Field(
        default_factory=dict, description="Per stage, work the tries that failed computed (the last try reads it back)."
    )


WORK_ATTRIBUTE = "scenecomplete_work"
"""On the exception of a scene that failed for good: its :class:`SceneWork`-like ledger, as a dict."""


class _Ledger:
    """Per task run, the tries so far and the steps they computed (a retry is a new call, same run)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._runs: dict[Any, dict[str, Any]] = {}

    def start(self, run_id: Any) -> dict[str, Any]:
        with self._lock:
            entry = self._runs.setdefault(run_id, {"attempts": 0, "started": time.perf_counter(), "work": {}})
            entry["attempts"] += 1
            return entry

    def add(self, entry: dict[str, Any], computed: dict[str, StepWork]) -> None:
        with self._lock:
            for stage, work in computed.items():
                total = entry["work"].setdefault(stage, StepWork())
                total.calls += work.calls
                total.seconds += work.seconds

    def finish(self, run_id: Any) -> None:
        with self._lock:
            self._runs.pop(run_id, None)

    def __reduce__(self):  # a task pickled by value (Dask) finds its worker's own ledger
        return (_ledger, ())


_LEDGER = _Ledger()


def _ledger() -> _Ledger:
    return _LEDGER


class CountingExecutor(MeteredExecutor):
    """The metered in-process executor, noting every step it computed (to count a failed try's work)."""

    def __init__(self) -> None:
        super().__init__()
        self.computed: dict[str, StepWork] = {}

    def submit(self, stage: str, *args: Any, **kwargs: Any) -> Any:
        result = super().submit(stage, *args, **kwargs)
        if getattr(result, "computed", False):
            work = self.computed.setdefault(stage, StepWork())
            work.calls += 1
            work.seconds += float(getattr(result, "seconds", 0.0))
        return result


@task(name="ingest", task_run_name="ingest-{scene_id}", **retry_options({}))
def ingest_task(
    dataset_url: str, layout: str | None, scene_id: str, store: ArtifactStore, ingest: IngestConfig
) -> FrameRef:
    """Read one frame with its dataset's reader, filter its depth, and copy it into the store by content.

    Retried like a stage: the dataset may live on the same object store as the results.
    """
    frame = read_frame(dataset_url, layout, scene_id, ingest.limits, store.s3_options).frame
    return ingest_frame(store, frame, ingest)


@task(name="reconstruct-scene", task_run_name="scene-{scene_id}", cache_policy=NO_CACHE, **retry_options({}))
def reconstruct_scene_task(
    dataset_url: str, layout: str | None, scene_id: str, config: PipelineConfig, store: ArtifactStore
) -> SceneWork:
    """One scene end to end inside one task (the dataset flow's unit of parallelism).

    The stages run in-process here, each still cached in the artifact store, so a retry after a
    transient failure (a storage outage, a GPU out of memory) resumes from the last finished
    step rather than from the start; the work a failed try computed is counted in the result
    (``failed_attempts``), since the try that succeeds reads it back. GPU stages hold a slot of
    the ``gpu`` concurrency limit while they run (see ``tasks.stages``), CPU stages none.

    The frame's budget counts from the start of this try (not from submission: waiting in
    the runner's queue is not the frame's cost). Running out of it is not retried: a retry would
    run out again. An ``s3://`` dataset is read with the store's S3 settings (the run's block).
    """
    context = TaskRunContext.get()
    run_id = context.task_run.id if context is not None else object()
    entry = _LEDGER.start(run_id)
    started_at = time.time()
    executor = CountingExecutor()
    try:
        # Tagged as the CLI's are, so a failed scene's record says where it stopped.
        with failing_as("read"):
            frame = read_frame(dataset_url, layout, scene_id, config.ingest.limits, store.s3_options).frame
        with failing_as("ingest"):
            frame_ref = ingest_frame(store, frame, config.ingest)
        manifest = reconstruct_scene(frame_ref, config, store, executor, started_at=started_at)
    except Exception as error:
        _LEDGER.add(entry, executor.computed)
        note = {"attempts": entry["attempts"], "work": {s: w.model_dump() for s, w in entry["work"].items()}}
        try:
            setattr(error, WORK_ATTRIBUTE, note)
        except AttributeError:  # an exception type with __slots__: the work goes uncounted
            pass
        if not is_transient(error) or entry["attempts"] > RETRIES:  # no try follows this one
            _LEDGER.finish(run_id)
        raise
    work = SceneWork(
        manifest=manifest, attempts=entry["attempts"], run_seconds=time.perf_counter() - entry["started"],
        failed_attempts={s: w.model_copy() for s, w in entry["work"].items()},
    )
    _LEDGER.finish(run_id)
    return work
