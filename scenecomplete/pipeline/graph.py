"""The scene graph: written once, run in-process or under Prefect.

enumerate → segment → per object × seed: inpaint → generate → scale → register → select
(jointly across objects) → export (scene files, then the manifest, last).

A frame's cost is bounded twice (``PipelineConfig.frame_budget_s`` and ``max_objects``): every
step checks the frame's deadline before it computes (see ``pipeline.budget``), and a
segmentation with more objects than ``max_objects`` fails the scene before any per-object work
is submitted, since that work grows with objects × seeds. Either way the scene is committed as
FAILED with one message and :class:`BudgetExceeded` is raised; what was computed stays stored.
"""

from __future__ import annotations

import logging

from scenecomplete.errors import BudgetExceeded
from scenecomplete.model import FrameRef, SceneManifest, SceneStatus, StageTiming
from scenecomplete.pipeline import export, steps
from scenecomplete.pipeline.budget import FrameBudget
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import Executor, failing_as
from scenecomplete.pipeline.results import SegmentResult, StepResult
from scenecomplete.storage import ArtifactStore

log = logging.getLogger(__name__)


def reconstruct_scene(
    frame_ref: FrameRef,
    config: PipelineConfig,
    store: ArtifactStore,
    executor: Executor,
    *,
    started_at: float | None = None,
) -> SceneManifest:
    """Reconstruct one stored frame; the returned manifest is already committed.

    ``started_at`` (``time.time()``) is when the frame's work began, so that its ingest counts
    against the budget too; default: now.

    Raises:
        BudgetExceeded: the frame ran out of time or has too many objects; its failed manifest
            is committed first.
    """
    budget = FrameBudget.start(frame_ref.scene_id, config.frame_budget_s, started_at)
    try:
        return _reconstruct(frame_ref, config, store, executor, budget)
    except BudgetExceeded as error:
        log.error("%s", error)
        export.commit_failure(store, frame_ref.scene_id, config, str(error), frame_ref)
        raise


def _reconstruct(
    frame_ref: FrameRef, config: PipelineConfig, store: ArtifactStore, executor: Executor, budget: FrameBudget | None
) -> SceneManifest:
    scene = frame_ref.scene_id
    stage = config.stage
    enumerated = executor.submit(
        "enumerate", steps.enumerate_objects, store, stage("enumerate"), frame_ref, label=f"{scene}", budget=budget
    )
    segmented = executor.submit(
        "segment", steps.segment_objects, store, stage("segment"), frame_ref, enumerated, label=f"{scene}", budget=budget
    )
    segmentation = executor.result(segmented)
    if not segmentation.masks:
        message = segmentation.message or "no objects were found on the table"
        log.warning("%s: %s; the reconstruction is empty", scene, message)
        timings = _timings([executor.result(enumerated), segmentation])
        with failing_as("export"):
            return export.commit_scene(store, frame_ref, config, segmentation, [], None, SceneStatus.EMPTY, message, timings)
    with failing_as("segment"):
        _check_object_count(scene, segmentation, config)
    if segmentation.table_plane is None:
        log.warning("%s: no table plane found; reconstructing without table constraints", scene)

    registered = []
    intermediate = [enumerated, segmented]
    count = len(segmentation.masks)
    for number, mask in enumerate(segmentation.masks, start=1):
        index = mask.object_index
        for seed in range(config.seeds):
            label = f"{scene}-obj{index}-seed{seed}"
            # Where a budget message says the scene was: the objects and seeds counted from 1.
            here = None if budget is None else budget.at(f"object {number} of {count}, seed {seed + 1} of {config.seeds}")
            inpainted = executor.submit(
                "inpaint", steps.inpaint_object, store, stage("inpaint"), frame_ref, segmented, index, seed,
                label=label, budget=here, object_index=index, seed=seed,
            )
            generated = executor.submit(
                "generate", steps.generate_shape, store, stage("generate"), frame_ref, segmented, inpainted,
                label=label, budget=here, object_index=index, seed=seed,
            )
            scaled = executor.submit(
                "scale", steps.scale_shape, store, stage("scale"), frame_ref, segmented, inpainted, generated,
                label=label, budget=here, object_index=index, seed=seed,
            )
            intermediate += [inpainted, generated, scaled]
            registered.append(
                executor.submit(
                    "register",
                    steps.register_shape,
                    store,
                    stage("register"),
                    frame_ref,
                    segmented,
                    inpainted,
                    generated,
                    scaled,
                    label=label,
                    budget=here,
                    object_index=index,
                    seed=seed,
                )
            )
    selected = executor.submit(
        "select", steps.select_scene, store, stage("select"), frame_ref, segmented, registered, label=f"{scene}",
        budget=None if budget is None else budget.at(f"{count} objects"),
    )
    results = [executor.result(handle) for handle in registered]
    selection = executor.result(selected)
    message = "" if segmentation.table_plane is not None else "no table plane found; reconstructed without table constraints"
    timings = _timings([executor.result(h) for h in intermediate] + results + [selection])
    with failing_as("export"):
        return export.commit_scene(
            store, frame_ref, config, segmentation, results, selection, SceneStatus.COMPLETE, message, timings
        )


def _check_object_count(scene: str, segmentation: SegmentResult, config: PipelineConfig) -> None:
    """Fail a frame whose segmentation is absurd before its objects × seeds work is submitted.

    A real tabletop holds a few to a few dozen objects; hundreds of segments are a fragmented
    segmentation (a textured cloth, a cluttered background taken for the table), and completing
    each of them would cost minutes while producing fragments. The segmentation itself is
    stored, so a rerun with a larger ``max_objects`` starts from it.
    """
    count = len(segmentation.masks)
    if config.max_objects is None or count <= config.max_objects:
        return
    raise BudgetExceeded(
        scene,
        f"segmentation found {count} objects, more than max_objects={config.max_objects} "
        f"({count} x {config.seeds} seeds = {count * config.seeds} hypotheses to complete); "
        "check the segmentation, or raise it with --set max_objects=...",
    )


_STAGE_OF = {
    "EnumerateResult": "enumerate",
    "SegmentResult": "segment",
    "InpaintResult": "inpaint",
    "GenerateResult": "generate",
    "ScaleResult": "scale",
    "RegisterResult": "register",
    "SelectResult": "select",
}


def _timings(results: list[StepResult]) -> list[StageTiming]:
    """Compute time per stage, summed over objects and seeds; results read from the store cost 0."""
    seconds: dict[str, float] = {}
    calls: dict[str, int] = {}
    for result in results:
        stage = _STAGE_OF[type(result).__name__]
        seconds[stage] = seconds.get(stage, 0.0) + (result.seconds if result.computed else 0.0)
        calls[stage] = calls.get(stage, 0) + int(result.computed)
    return [StageTiming(stage=stage, seconds=seconds[stage], calls=calls[stage]) for stage in seconds]
