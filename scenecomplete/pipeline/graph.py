"""The scene graph: written once, run in-process or under Prefect.

The graph is the step table (``pipeline.steps.STEPS``) run in order: today enumerate → segment
→ per object × seed: inpaint → generate → scale → register → select (jointly across objects)
→ simulate (MJCF/URDF and the settle check) → export (scene files, then the manifest, last).
A per-hypothesis row runs once per object of the segmentation and seed; a per-scene row after
them receives every hypothesis's result.

A frame's cost is bounded twice (``PipelineConfig.frame_budget_s`` and ``max_objects``): every
step checks the frame's deadline before it computes (see ``pipeline.budget``), and a
segmentation with more objects than ``max_objects`` fails the scene before any per-object work
is submitted, since that work grows with objects × seeds. Either way the scene is committed as
FAILED with one message and :class:`BudgetExceeded` is raised; what was computed stays stored.
"""

from __future__ import annotations

import logging
from typing import Any

from scenecomplete.errors import BudgetExceeded
from scenecomplete.model import FrameRef, SceneManifest, SceneStatus, StageTiming
from scenecomplete.pipeline import export, steps
from scenecomplete.pipeline.budget import FrameBudget
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import Executor, failing_as
from scenecomplete.pipeline.results import SegmentResult, StepResult
from scenecomplete.pipeline.table import Step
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
    """Submit every row of the step table: per-scene rows once, per-hypothesis rows once per
    object of the segmentation and seed, each hypothesis's rows one after another (the
    in-process pool runs steps in submission order, so a step only waits on earlier ones)."""
    scene = frame_ref.scene_id
    named: dict[str, Any] = {"frame_ref": frame_ref}  # inputs by name: results of the rows so far
    submitted: list[Any] = []
    hypotheses: list[dict[str, Any]] | None = None
    segmentation: SegmentResult | None = None
    rows = list(steps.STEPS)
    while rows:
        step = rows.pop(0)
        if step.per == "scene":
            inputs = [_scene_input(name, named, hypotheses) for name in step.inputs]
            # After the fan-out a budget message counts the objects the scene turned out to have.
            here = budget if budget is None or segmentation is None else budget.at(f"{len(segmentation.masks)} objects")
            handle = executor.submit(
                step.stage, step.run, store, config.stage(step.stage), *inputs, label=scene, budget=here
            )
            named[step.output] = handle
            submitted.append(handle)
            continue
        # The fan-out: its objects are the segmentation's, known only once it is done.
        segmentation = executor.result(named["segmentation"])
        if not segmentation.masks:
            message = segmentation.message or "no objects were found on the table"
            log.warning("%s: %s; the reconstruction is empty", scene, message)
            timings = _timings([executor.result(handle) for handle in submitted])
            with failing_as("export"):
                return export.commit_scene(store, frame_ref, config, segmentation, [], None, SceneStatus.EMPTY, message, timings)
        with failing_as("segment"):
            _check_object_count(scene, segmentation, config)
        if segmentation.table_plane is None:
            log.warning("%s: no table plane found; reconstructing without table constraints", scene)
        chain = [step]
        while rows and rows[0].per == "hypothesis":
            chain.append(rows.pop(0))
        hypotheses = _fan_out(frame_ref, config, store, executor, budget, named, segmentation, chain, submitted)

    if segmentation is None or hypotheses is None:
        raise RuntimeError("the step table has no per-hypothesis rows: nothing makes the scene's objects")
    # The export reads its outputs by name: the segmentation, the registered hypotheses it
    # places, the selection among them and the simulator files made of it (the simulate row).
    # Any other row only adds its work to the timings.
    results = [executor.result(own["registered"]) for own in hypotheses]
    selection = executor.result(named["selection"])
    simulation = executor.result(named["simulation"]) if "simulation" in named else None
    message = "" if segmentation.table_plane is not None else "no table plane found; reconstructed without table constraints"
    timings = _timings([executor.result(handle) for handle in submitted])
    with failing_as("export"):
        return export.commit_scene(
            store, frame_ref, config, segmentation, results, selection, SceneStatus.COMPLETE, message, timings,
            simulation=simulation,
        )


def _fan_out(
    frame_ref: FrameRef,
    config: PipelineConfig,
    store: ArtifactStore,
    executor: Executor,
    budget: FrameBudget | None,
    named: dict[str, Any],
    segmentation: SegmentResult,
    chain: list[Step],
    submitted: list[Any],
) -> list[dict[str, Any]]:
    """Submit the per-hypothesis rows for every object and seed; each hypothesis's inputs by name."""
    scene = frame_ref.scene_id
    count = len(segmentation.masks)
    hypotheses = []
    for number, mask in enumerate(segmentation.masks, start=1):
        index = mask.object_index
        for seed in range(config.seeds):
            # Where a budget message says the scene was: the objects and seeds counted from 1.
            here = None if budget is None else budget.at(f"object {number} of {count}, seed {seed + 1} of {config.seeds}")
            own = {**named, "object_index": index, "seed": seed}
            for step in chain:
                handle = executor.submit(
                    step.stage, step.run, store, config.stage(step.stage), *(own[name] for name in step.inputs),
                    label=f"{scene}-obj{index}-seed{seed}", budget=here, object_index=index, seed=seed,
                )
                own[step.output] = handle
                submitted.append(handle)
            hypotheses.append(own)
    return hypotheses


def _scene_input(name: str, named: dict[str, Any], hypotheses: list[dict[str, Any]] | None) -> Any:
    """A per-scene row's input: a scene-level result, or every hypothesis's result of that name."""
    if name in named:
        return named[name]
    if hypotheses is not None and hypotheses and name in hypotheses[0]:
        return [own[name] for own in hypotheses]
    raise KeyError(f"no earlier row of the step table produces {name!r}")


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


def _timings(results: list[StepResult]) -> list[StageTiming]:
    """Compute time per stage, summed over objects and seeds; results read from the store cost 0."""
    stage_of_result = {step.result: step.stage for step in steps.STEPS}
    seconds: dict[str, float] = {}
    calls: dict[str, int] = {}
    for result in results:
        stage = stage_of_result[type(result)]
        seconds[stage] = seconds.get(stage, 0.0) + (result.seconds if result.computed else 0.0)
        calls[stage] = calls.get(stage, 0) + int(result.computed)
    return [StageTiming(stage=stage, seconds=seconds[stage], calls=calls[stage]) for stage in seconds]
