"""One Prefect task per stage, each a thin wrapper of a library step.

The tasks own only orchestration: retries for transient failures (see ``tasks.retry``), cache
keys equal to the artifact digests (so Prefect and the artifact store agree on what "the same
work" is), run names that carry scene, object and seed, and the ``gpu`` tag that a Prefect
concurrency limit meters. Results are the steps' small pydantic references, persisted as JSON —
never pickles of arrays.

GPU metering. A stage whose backend says ``uses_gpu()`` runs under the tag-based concurrency
limit ``gpu`` (``prefect concurrency-limit create gpu 1``: at most one model on the GPU at a
time, server-wide). Two paths lead to a GPU stage and both take a slot of that same limit:

* the scene flow submits each stage as its own task, tagged ``gpu`` (the task engine waits
  for a slot before the task starts);
* the dataset flow runs a whole scene inside one task; there, :class:`MeteredExecutor` holds a
  slot of the limit around each GPU step only, so CPU stages of other scenes keep running.

The tag is ``$SCENECOMPLETE_GPU_TAG`` when set (read when a stage is submitted, on the machine
that runs it), so each GPU machine can have a limit of its own: ``gpu-host1``, ``gpu-host2``, ...
No limit of that name means no metering (nothing waits).
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

from prefect import task

from scenecomplete.pipeline import steps
from scenecomplete.pipeline.budget import FrameBudget
from scenecomplete.pipeline.executor import InProcessExecutor, failing_as
from scenecomplete.pipeline.results import StepResult
from scenecomplete.stages.registry import BackendConfig
from scenecomplete.storage import ArtifactStore
from tasks.retry import retry_options

GPU_TAG = "gpu"
GPU_TAG_VARIABLE = "SCENECOMPLETE_GPU_TAG"


def gpu_tag(environ: Mapping[str, str] | None = None) -> str:
    """The tag (and concurrency-limit name) GPU stages run under: ``$SCENECOMPLETE_GPU_TAG`` or ``gpu``."""
    env = os.environ if environ is None else environ
    return (env.get(GPU_TAG_VARIABLE) or "").strip() or GPU_TAG


def stage_tags(config: BackendConfig, environ: Mapping[str, str] | None = None) -> list[str]:
    """Tags of a stage task: the GPU tag when the backend runs a model on a GPU, else none."""
    return [gpu_tag(environ)] if config.uses_gpu() else []


def step_cache_key(context: Any, parameters: dict[str, Any]) -> str | None:
    """The artifact digest of the call, qualified by the store (results name that store's keys);
    None, so that Prefect's copy is not used, unless the store's own result checks out."""
    store = parameters["store"]
    config = parameters["config"]
    # The frame's budget decides whether a step may start, never what it computes.
    inputs = {name: value for name, value in parameters.items() if name not in ("store", "config", "budget")}
    # Prefect's copy names artifacts it cannot vouch for: a damaged or deleted mesh behind it
    # would fail every rerun. Without a key the task runs the step, which recomputes the damage.
    if not steps.is_stored(store, config, **inputs):
        return None
    store_tag = hashlib.sha256(store.url.encode()).hexdigest()[:12]
    return f"{config.stage}-{config.name}-{steps.step_digest(config, **inputs)}-{store_tag}"


def _stage_task(fn, name: str):
    return task(
        fn,
        name=name,
        **retry_options({}),  # the production schedule; submit() re-reads the delay scale
        cache_key_fn=step_cache_key,
        persist_result=True,
        result_serializer="json",
    )


@functools.cache
def stage_task(stage: str, run: Callable[..., StepResult]):
    """The Prefect task of a row of the step table (one per stage, made once)."""
    return _stage_task(run, stage)


class PrefectExecutor:
    """Runs the scene graph's steps as Prefect tasks; handles are Prefect futures.

    The graph submits a whole scene at once, so the frame's budget travels into every task as
    its ``budget`` parameter and the step checks it when the task starts (after its inputs are
    done), not here: a task queued behind the deadline fails at once instead of computing.
    """

    def __init__(self) -> None:
        self._retry = retry_options()
        self._submitted: list[Any] = []

    def submit(
        self,
        stage: str,
        fn: Callable[..., Any],
        store: ArtifactStore,
        config: BackendConfig,
        *inputs: Any,
        label: str,
        budget: FrameBudget | None = None,
        object_index: int | None = None,
        seed: int | None = None,
    ):
        options: dict[str, Any] = {"task_run_name": f"{stage}-{label}", **self._retry}
        tags = stage_tags(config)
        if tags:
            options["tags"] = tags
        future = stage_task(stage, fn).with_options(**options).submit(store, config, *inputs, budget=budget)
        self._submitted.append(future)
        return future

    def result(self, handle: Any) -> StepResult:
        handle.wait()
        if handle.state.name == "NotReady":
            # An input of this step failed, so it never ran and its own error would only say
            # "not ready": raise the scene's first failure instead (a step out of budget, say).
            for earlier in self._submitted:
                if earlier is handle:
                    break
                if earlier.state.is_failed():
                    earlier.result()
        value: StepResult = handle.result()
        if handle.state.name == "Cached":  # Prefect served it: nothing was computed this run
            value = value.model_copy(update={"computed": False})
        return value


@contextmanager
def gpu_slot(tag: str | None = None) -> Iterator[None]:
    """Hold one slot of the GPU tag's concurrency limit (a no-op when no such limit exists).

    Inside a task run the slot is leased to that run, as the task engine does for tags, so the
    UI shows who holds it and a crashed worker's slot is freed when its lease expires.
    """
    from prefect.concurrency.sync import concurrency

    name = f"tag:{tag or gpu_tag()}"
    # Prefect's context manager warns on every call when the limit does not exist, and a
    # CPU-only deployment has none: only a limit someone created is metered.
    if not _limit_exists(name):
        yield
        return
    with concurrency(name, occupy=1, holder=_lease_holder(), lease_duration=60):
        yield


def _limit_exists(name: str) -> bool:
    from prefect import get_client
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            client.read_global_concurrency_limit_by_name(name)
        except ObjectNotFound:
            return False
    return True


def _lease_holder() -> Any:
    """The task run a slot is leased to (None outside a task run)."""
    from prefect.client.schemas.objects import ConcurrencyLeaseHolder
    from prefect.context import TaskRunContext

    context = TaskRunContext.get()
    return ConcurrencyLeaseHolder(type="task_run", id=context.task_run.id) if context else None


class MeteredExecutor(InProcessExecutor):
    """In-process steps (a whole scene inside one task) with GPU steps metered by the gpu limit."""

    def __init__(self, slot: Callable[[], Any] = gpu_slot) -> None:
        super().__init__()
        self._slot = slot

    def submit(
        self,
        stage: str,
        fn: Callable[..., Any],
        store: ArtifactStore,
        config: BackendConfig,
        *inputs: Any,
        label: str,
        budget: FrameBudget | None = None,
        object_index: int | None = None,
        seed: int | None = None,
    ) -> Any:
        submit = functools.partial(
            super().submit, stage, fn, store, config, *inputs,
            label=label, budget=budget, object_index=object_index, seed=seed,
        )
        if not config.uses_gpu() or steps.is_stored(store, config, *inputs):  # a stored result needs no GPU
            return submit()
        if budget is not None:
            with failing_as(stage):
                budget.check(stage)  # before waiting for a GPU slot, which may take long
        with self._slot():
            return submit()
