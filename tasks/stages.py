"""One Prefect task per stage, each a thin wrapper of a library step.

The tasks own only orchestration: retries for transient failures, cache keys equal to the
artifact digests (so Prefect and the artifact store agree on what "the same work" is), run names
that carry scene, object and seed, and the ``gpu`` tag that a concurrency limit meters. Results
are the steps' small pydantic references, persisted as JSON — never pickles of arrays.
"""

from __future__ import annotations

import hashlib
from typing import Any

from prefect import task

from scenecomplete.pipeline import steps
from scenecomplete.pipeline.results import StepResult
from tasks.retry import RETRIES, RETRY_DELAYS, RETRY_JITTER, retry_if_transient

GPU_TAG = "gpu"


def step_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    """The artifact digest of the call, qualified by the store (results name that store's keys)."""
    store = parameters["store"]
    config = parameters["config"]
    rest = [value for name, value in parameters.items() if name not in ("store", "config")]
    store_tag = hashlib.sha256(store.url.encode()).hexdigest()[:12]
    return f"{config.stage}-{config.name}-{steps.step_digest(config, *rest)}-{store_tag}"


def _stage_task(fn, name: str):
    return task(
        fn,
        name=name,
        retries=RETRIES,
        retry_delay_seconds=RETRY_DELAYS,
        retry_jitter_factor=RETRY_JITTER,
        retry_condition_fn=retry_if_transient,
        cache_key_fn=step_cache_key,
        persist_result=True,
        result_serializer="json",
    )


enumerate_task = _stage_task(steps.enumerate_objects, "enumerate")
segment_task = _stage_task(steps.segment_objects, "segment")
inpaint_task = _stage_task(steps.inpaint_object, "inpaint")
generate_task = _stage_task(steps.generate_shape, "generate")
scale_task = _stage_task(steps.scale_shape, "scale")
register_task = _stage_task(steps.register_shape, "register")
select_task = _stage_task(steps.select_scene, "select")

TASK_OF_STEP = {
    steps.enumerate_objects: enumerate_task,
    steps.segment_objects: segment_task,
    steps.inpaint_object: inpaint_task,
    steps.generate_shape: generate_task,
    steps.scale_shape: scale_task,
    steps.register_shape: register_task,
    steps.select_scene: select_task,
}


class PrefectExecutor:
    """Runs the scene graph's steps as Prefect tasks; handles are Prefect futures."""

    def submit(self, stage: str, fn, *args: Any, label: str):
        config = args[1]
        options: dict[str, Any] = {"task_run_name": f"{stage}-{label}"}
        if config.uses_gpu():
            options["tags"] = [GPU_TAG]
        return TASK_OF_STEP[fn].with_options(**options).submit(*args)

    def result(self, handle: Any) -> StepResult:
        value: StepResult = handle.result()
        if handle.state.name == "Cached":  # Prefect served it: nothing was computed this run
            value = value.model_copy(update={"computed": False})
        return value
