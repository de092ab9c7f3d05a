"""Writing a scene's result: per-object meshes, scene.glb, poses.json, a preview, the manifest.

A commit writes its files under a version folder of its own (``scenes/<id>/v/<version>/``) and
then installs the manifest, which names exactly those files with their hashes. A crash at any
point leaves the previous committed result intact, or none — never one that looks complete, and
never a file of an earlier run that the manifest still reaches. A commit that fails removes its
version folder; one killed outright leaves it to the store's garbage collection.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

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
from scenecomplete.pipeline.results import RegisterResult, SegmentResult, SelectResult, SimulateResult
from scenecomplete.pipeline.samples import uncertainty_colours, write_samples
from scenecomplete.storage import ArtifactStore

if TYPE_CHECKING:
    import trimesh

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
        for stage in config.stages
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
    *,
    simulation: SimulateResult | None = None,
) -> SceneManifest:
    """Write the chosen scene's files under a fresh version folder, then commit its manifest.

    ``simulation`` (the simulate step's result) adds the simulator files beside ``scene.glb``
    and the settle check to the manifest's metrics."""
    scene = frame_ref.scene_id
    version = store.new_scene_version()
    try:
        manifest = _write_scene(
            store, version, frame_ref, config, segmentation, registered, selection, status, message, timings, simulation
        )
    except BaseException:
        _discard(store, scene, version)
        raise
    try:
        store.commit_manifest(manifest)
    except BaseException:
        # The install may have landed before the error (an interrupt during the cleanup after
        # it): then the version is the scene's result and must stay.
        if not _names_version(store, scene, version):
            _discard(store, scene, version)
        raise
    return manifest


def _discard(store: ArtifactStore, scene_id: str, version: str) -> None:
    try:
        store.remove_version(scene_id, version)
    except Exception:  # noqa: BLE001 - the first error is the one to report; the store's GC removes the rest
        pass


def _names_version(store: ArtifactStore, scene_id: str, version: str) -> bool:
    try:
        current = store.read_manifest(scene_id)
    except Exception:  # noqa: BLE001 - unknown: keep the files, the store's GC decides later
        return True
    return current is not None and current.version == version


def _write_scene(
    store: ArtifactStore,
    version: str,
    frame_ref: FrameRef,
    config: PipelineConfig,
    segmentation: SegmentResult,
    registered: Sequence[RegisterResult],
    selection: SelectResult | None,
    status: SceneStatus,
    message: str,
    timings: Sequence[StageTiming],
    simulation: SimulateResult | None = None,
) -> SceneManifest:
    scene = frame_ref.scene_id

    def key(name: str) -> str:
        return store.version_key(scene, version, name)

    by_key = {(r.object_index, r.seed): r for r in registered}
    objects: list[PlacedObject] = []
    files = {}
    chosen_meshes = []
    for mask in segmentation.masks:
        index = mask.object_index
        order = list(selection.ranking.get(index, ())) if selection is not None else []
        if not order:
            continue
        assert selection is not None  # an object has an order only from a selection
        hypotheses = _hypotheses(config, index, order, by_key, selection)
        best = by_key[(index, order[0])]
        mesh = store.get_mesh(best.mesh)
        files[f"mesh/{index}"] = store.put_mesh(key(f"objects/obj_{index:03d}.ply"), mesh)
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

    files["poses"] = store.put_json(key("poses.json"), _poses_document(scene, objects, key))
    files["scene_glb"] = store.put_bytes(key("scene.glb"), scene_glb(chosen_meshes), "model/gltf-binary")
    files["preview"] = store.put_image(key("preview.png"), preview_image(store, frame_ref, chosen_meshes))
    if selection is not None and len(selection.samples) > 1 and objects:
        files.update(_write_samples(store, key, frame_ref, selection, by_key, objects, chosen_meshes))
    simulated, metrics = _write_simulation(store, key, simulation)
    files.update(simulated)
    return SceneManifest(
        scene_id=scene,
        version=version,
        status=status,
        frame=frame_ref,
        profile=config.profile,
        stages=stage_provenance(config),
        objects=tuple(objects),
        files=files,
        timings=tuple(timings),
        message=message,
        metrics=metrics,
    )


def _poses_document(scene: str, objects: Sequence[PlacedObject], key) -> dict:
    """``poses.json``: every placed object's prompt, mesh and object-to-camera pose."""
    return {
        "scene_id": scene,
        "frame": "camera (OpenCV: x right, y down, z forward), metres; pose = object-to-camera",
        "objects": [
            {
                "index": placed.object_index,
                "prompt": placed.prompt.text,
                "mesh": key(f"objects/obj_{placed.object_index:03d}.ply"),
                "pose": [list(row) for row in placed.pose.matrix],
                "score": placed.hypotheses[0].score if placed.hypotheses else None,
            }
            for placed in objects
        ],
    }


def _write_simulation(store: ArtifactStore, key, simulation: SimulateResult | None) -> tuple[dict, dict]:
    """The simulator files (``simulation/`` for the selected scene, ``samples/<k>/simulation/``
    for each further sample; see docs/simulation.md) and the settle checks for the manifest's metrics."""
    if simulation is None:
        return {}, {}
    files: dict = {}
    metrics: dict[str, Any] = {}
    for export in simulation.exports:
        folder = "simulation" if export.sample is None else f"samples/{export.sample}/simulation"
        for name, ref in export.files.items():
            files[f"{folder}/{name}"] = store.put_bytes(key(f"{folder}/{name}"), store.get_bytes(ref), ref.media_type)
        summary = {
            **export.report.summary(),
            "per_object": [
                o.model_dump(include={"index", "displacement_m", "rotation_deg", "penetration_m", "settled"})
                for o in export.report.objects
            ],
        }
        if export.sample is None:
            metrics["settle"] = summary
        else:
            metrics.setdefault("settle_samples", {})[str(export.sample)] = summary
    return files, metrics


def _write_samples(store, key, frame_ref, selection, by_key, objects, chosen_meshes) -> dict:
    """The drawn scenes, each object's uncertainty and the preview coloured by it (``pipeline.samples``)."""
    prompts = {placed.object_index: placed.prompt.text for placed in objects}
    files, uncertainties = write_samples(store, key, frame_ref.scene_id, selection, by_key, prompts, scene_glb)
    value = {u.object_index: u.value for u in uncertainties}
    colours = uncertainty_colours([value.get(index, 0.0) for index, *_ in chosen_meshes])
    image = preview_image(store, frame_ref, chosen_meshes, colours=colours)
    files["uncertainty_preview"] = store.put_image(key("uncertainty.png"), image)
    return files


def _hypotheses(
    config: PipelineConfig,
    index: int,
    order: Sequence[int],
    by_key: dict[tuple[int, int], RegisterResult],
    selection: SelectResult,
) -> tuple[MeshHypothesis, ...]:
    """An object's hypotheses as the manifest records them, best first."""
    generate = config.stage("generate")
    return tuple(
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
    manifest = SceneManifest(
        scene_id=scene_id,
        status=SceneStatus.FAILED,
        frame=frame_ref,
        profile=config.profile,
        stages=stage_provenance(config),
        message=message[:4000],
        failure=failure,
    )
    # Decided inside the manifest's compare-and-swap, so a good result that a concurrent run
    # commits between a look and the write is never replaced.
    installed = store.commit_manifest(
        manifest, replace_if=lambda existing: existing is None or existing.status is SceneStatus.FAILED
    )
    return manifest if installed is not None else None


def scene_glb(meshes: Sequence[tuple[int, str, trimesh.Trimesh, np.ndarray]]) -> bytes:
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


def instance_panel(
    meshes: Sequence[trimesh.Trimesh],
    intrinsics,
    background: np.ndarray,
    colour_index: Sequence[int] | None = None,
    colours: np.ndarray | None = None,
) -> np.ndarray:
    """Camera-frame meshes rendered over a darkened ``background``, one palette colour each
    (or ``colours[i]``, ``(N, 3)`` uint8, for mesh ``i``)."""
    from scenecomplete.geometry.render import render_meshes

    panel = (np.asarray(background) * 0.35).astype(np.uint8)
    if not meshes:
        return panel
    result = render_meshes(list(meshes), intrinsics)
    hit = result.instance >= 0
    if colours is None:
        indices = np.asarray(colour_index if colour_index is not None else range(len(meshes)))
        colours = PALETTE[indices % len(PALETTE)]
    shade = np.clip(result.shading, 0.25, 1.0)[..., None]
    panel[hit] = (colours[result.instance[hit]] * shade[hit]).astype(np.uint8)
    return panel


def preview_image(
    store: ArtifactStore,
    frame_ref: FrameRef,
    meshes: Sequence[tuple[int, str, trimesh.Trimesh, np.ndarray]],
    *,
    colours: np.ndarray | None = None,
) -> np.ndarray:
    """Input RGB beside the reconstruction rendered from the camera, shaded, one colour per object
    (the palette's, or ``colours``: ``(N, 3)`` uint8 per mesh)."""
    rgb = store.get_image(frame_ref.rgb)
    placed = []
    for _, _, mesh, pose in meshes:
        m = mesh.copy()
        m.apply_transform(pose)
        placed.append(m)
    render = instance_panel(placed, frame_ref.intrinsics, rgb, [index for index, *_ in meshes], colours)
    return np.concatenate([rgb, render], axis=1)
