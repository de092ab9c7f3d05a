"""The scene graph: written once, run in-process or under Prefect.

enumerate → segment → per object × seed: inpaint → generate → scale → register → select
(jointly across objects) → export (scene files, then the manifest, last).
"""

from __future__ import annotations

import logging

from scenecomplete.model import FrameRef, SceneManifest, SceneStatus, StageTiming
from scenecomplete.pipeline import export, steps
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.executor import Executor
from scenecomplete.pipeline.results import StepResult
from scenecomplete.storage import ArtifactStore

log = logging.getLogger(__name__)


def reconstruct_scene(
    frame_ref: FrameRef, config: PipelineConfig, store: ArtifactStore, executor: Executor
) -> SceneManifest:
    """Reconstruct one stored frame; the returned manifest is already committed."""
    scene = frame_ref.scene_id
    stage = config.stage
    enumerated = executor.submit("enumerate", steps.enumerate_objects, store, stage("enumerate"), frame_ref, label=f"{scene}")
    segmented = executor.submit(
        "segment", steps.segment_objects, store, stage("segment"), frame_ref, enumerated, label=f"{scene}"
    )
    segmentation = executor.result(segmented)
    if not segmentation.masks:
        message = segmentation.message or "no objects were found on the table"
        log.warning("%s: %s; the reconstruction is empty", scene, message)
        timings = _timings([executor.result(enumerated), segmentation])
        return export.commit_scene(store, frame_ref, config, segmentation, [], None, SceneStatus.EMPTY, message, timings)
    if segmentation.table_plane is None:
        log.warning("%s: no table plane found; reconstructing without table constraints", scene)

    registered = []
    intermediate = [enumerated, segmented]
    for mask in segmentation.masks:
        index = mask.object_index
        for seed in range(config.seeds):
            label = f"{scene}-obj{index}-seed{seed}"
            inpainted = executor.submit(
                "inpaint", steps.inpaint_object, store, stage("inpaint"), frame_ref, segmented, index, seed, label=label
            )
            generated = executor.submit(
                "generate", steps.generate_shape, store, stage("generate"), frame_ref, segmented, inpainted, label=label
            )
            scaled = executor.submit(
                "scale", steps.scale_shape, store, stage("scale"), frame_ref, segmented, inpainted, generated, label=label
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
                )
            )
    selected = executor.submit(
        "select", steps.select_scene, store, stage("select"), frame_ref, segmented, registered, label=f"{scene}"
    )
    results = [executor.result(handle) for handle in registered]
    selection = executor.result(selected)
    message = "" if segmentation.table_plane is not None else "no table plane found; reconstructed without table constraints"
    timings = _timings([executor.result(h) for h in intermediate] + results + [selection])
    return export.commit_scene(
        store, frame_ref, config, segmentation, results, selection, SceneStatus.COMPLETE, message, timings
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
