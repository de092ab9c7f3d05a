"""Writing a scene's result: per-object meshes, scene.glb, poses.json, a preview, the manifest.

The manifest is committed last and names every file with its hash, so a crash at any point
leaves either the previous committed result or none — never one that looks complete.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scenecomplete.model import (
    FrameRef,
    MeshHypothesis,
    PlacedObject,
    Provenance,
    SceneFailure,
    SceneManifest,
    SceneStatus,
    StageTiming,
)
from scenecomplete.pipeline.config import PipelineConfig
from scenecomplete.pipeline.results import RegisterResult, SegmentResult, SelectResult
from scenecomplete.stages.registry import STAGES
from scenecomplete.storage import ArtifactStore

# Distinct colours for the preview and scene.glb, one per object (tab10).
PALETTE = np.array(
    [
        [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
        [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
    ],
    dtype=np.uint8,
)


def stage_provenance(config: PipelineConfig) -> dict[str, Provenance]:
    return {
        stage: Provenance(
            stage=stage,
            backend=config.stage(stage).name,
            version=config.stage(stage).key_version(),
            params=config.stage(stage).key_params(),
        )
        for stage in STAGES
    }


def commit_scene(
    store: ArtifactStore,
    frame_ref: FrameRef,
    config: PipelineConfig,
    segmentation: SegmentResult,
    registered: Sequence[RegisterResult],
    selection: SelectResult | None,
    status: SceneStatus,
    message: str,
    timings: Sequence[StageTiming],
) -> SceneManifest:
    """Write the chosen scene's files, then commit its manifest."""
    scene = frame_ref.scene_id
    by_key = {(r.object_index, r.seed): r for r in registered}
    generate = config.stage("generate")
    objects: list[PlacedObject] = []
    files = {}
    chosen_meshes = []
    for mask in segmentation.masks:
        index = mask.object_index
        order = list(selection.ranking.get(index, ())) if selection is not None else []
        if not order:
            continue
        hypotheses = tuple(
            MeshHypothesis(
                object_index=index,
                mesh=by_key[(index, seed)].mesh,
                provenance=Provenance(
                    stage="generate",
                    backend=generate.name,
                    version=generate.key_version(),
                    params=generate.key_params(),
                    seed=seed,
                    inputs=(by_key[(index, seed)].digest,),
                ),
                pose=by_key[(index, seed)].pose,
                score=selection.scores.get(f"{index}/{seed}"),
                score_terms=selection.terms.get(f"{index}/{seed}", {}),
                watertight=by_key[(index, seed)].watertight,
            )
            for seed in order
        )
        best = by_key[(index, order[0])]
        mesh = store.get_mesh(best.mesh)
        files[f"mesh/{index}"] = store.put_mesh(store.scene_key(scene, f"objects/obj_{index:03d}.ply"), mesh)
        objects.append(
            PlacedObject(
                object_index=index,
                prompt=mask.prompt,
                mask=mask,
                mesh=files[f"mesh/{index}"],
                pose=best.pose,
                hypotheses=hypotheses,
            )
        )
        chosen_meshes.append((index, mask.prompt.text, mesh, best.pose.as_matrix()))

    files["poses"] = store.put_json(
        store.scene_key(scene, "poses.json"),
        {
            "scene_id": scene,
            "frame": "camera (OpenCV: x right, y down, z forward), metres; pose = object-to-camera",
            "objects": [
                {
                    "index": placed.object_index,
                    "prompt": placed.prompt.text,
                    "mesh": store.scene_key(scene, f"objects/obj_{placed.object_index:03d}.ply"),
                    "pose": [list(row) for row in placed.pose.matrix],
                    "score": placed.hypotheses[0].score if placed.hypotheses else None,
                }
                for placed in objects
            ],
        },
    )
    files["scene_glb"] = store.put_bytes(
        store.scene_key(scene, "scene.glb"), scene_glb(chosen_meshes), "model/gltf-binary"
    )
    files["preview"] = store.put_image(store.scene_key(scene, "preview.png"), preview_image(store, frame_ref, chosen_meshes))
    manifest = SceneManifest(
        scene_id=scene,
        status=status,
        frame=frame_ref,
        profile=config.profile,
        stages=stage_provenance(config),
        objects=tuple(objects),
        files=files,
        timings=tuple(timings),
        message=message,
    )
    store.commit_manifest(manifest)
    return manifest


def commit_failure(
    store: ArtifactStore,
    scene_id: str,
    config: PipelineConfig,
    message: str,
    frame_ref: FrameRef | None = None,
    *,
    failure: SceneFailure | None = None,
) -> SceneManifest | None:
    """Commit a failed manifest with its reason, unless a good result exists (a failed rerun
    never hides one); returns what was committed, or None.

    It names no files: the steps a failed scene finished stay in the store under their own keys
    (a rerun reuses them), but nothing under the scene's folder claims to be its result.
    ``failure`` is the structured account (stage, object, seed, error) kept beside ``message``.
    """
    existing = store.read_manifest(scene_id)
    if existing is not None and existing.status is not SceneStatus.FAILED:
        return None
    manifest = SceneManifest(
        scene_id=scene_id,
        status=SceneStatus.FAILED,
        frame=frame_ref,
        profile=config.profile,
        stages=stage_provenance(config),
        message=message[:4000],
        failure=failure,
    )
    store.commit_manifest(manifest)
    return manifest


def scene_glb(meshes: Sequence[tuple[int, str, object, np.ndarray]]) -> bytes:
    """Every object as its own named geometry, placed in the camera frame (metres, no axis change)."""
    import trimesh

    scene = trimesh.Scene()
    for index, prompt, mesh, pose in meshes:
        coloured = mesh.copy()
        coloured.visual = trimesh.visual.ColorVisuals(coloured, face_colors=np.r_[PALETTE[index % len(PALETTE)], 255])
        name = f"obj_{index:03d}_{prompt.replace(' ', '_')}"
        scene.add_geometry(coloured, node_name=name, geom_name=name, transform=pose)
    if not meshes:
        # An empty scene still opens: glTF allows a scene with no nodes, trimesh needs a geometry.
        scene.add_geometry(trimesh.points.PointCloud(np.zeros((1, 3))), node_name="empty")
    return scene.export(file_type="glb")


def instance_panel(meshes: Sequence[object], intrinsics, background: np.ndarray, colour_index: Sequence[int] | None = None) -> np.ndarray:
    """Camera-frame meshes rendered over a darkened ``background``, one palette colour each."""
    from scenecomplete.geometry.render import render_meshes

    panel = (np.asarray(background) * 0.35).astype(np.uint8)
    if not meshes:
        return panel
    result = render_meshes(list(meshes), intrinsics)
    hit = result.instance >= 0
    indices = np.asarray(colour_index if colour_index is not None else range(len(meshes)))
    colours = PALETTE[indices % len(PALETTE)]
    shade = np.clip(result.shading, 0.25, 1.0)[..., None]
    panel[hit] = (colours[result.instance[hit]] * shade[hit]).astype(np.uint8)
    return panel


def preview_image(store: ArtifactStore, frame_ref: FrameRef, meshes: Sequence[tuple[int, str, object, np.ndarray]]) -> np.ndarray:
    """Input RGB beside the reconstruction rendered from the camera, shaded, one colour per object."""
    rgb = store.get_image(frame_ref.rgb)
    placed = []
    for _, _, mesh, pose in meshes:
        m = mesh.copy()
        m.apply_transform(pose)
        placed.append(m)
    render = instance_panel(placed, frame_ref.intrinsics, rgb, [index for index, *_ in meshes])
    return np.concatenate([rgb, render], axis=1)
