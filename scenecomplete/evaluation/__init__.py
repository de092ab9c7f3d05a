"""Evaluation metrics: MIoU, Chamfer distance, EMD / MMD-EMD, grasp collision (GC), and
ground-truth-free agreement with the observation.

Everything here is a pure function of meshes and arrays (metres, one common frame: the camera
frame in this project), randomness comes only from the ``rng`` argument (a seed or a
``numpy.random.Generator``), and inputs are checked at the boundary with
:class:`~scenecomplete.errors.InputError` naming the argument.

:func:`scene_metrics` computes the paper's metrics for one scene; the modules hold the pieces:

* :mod:`.volume`: inside tests, MIoU (scene union) and per-object IoU, with Monte-Carlo errors.
* :mod:`.surface`: surface sampling, CD, EMD, MMD-EMD (and how objects are paired for each).
* :mod:`.matching`: pairing reconstructed and GT objects by mask IoU or centroid distance.
* :mod:`.grasps`: antipodal grasp sampler, parallel-jaw collision model, GC.
* :mod:`.observation`: surface agreement, free-space violation, interpenetration, depth disagreement.
* :mod:`.collision`: the parallel-jaw gripper model and its collision test.
* :mod:`.samples`: best of N, diversity, fidelity, calibration and robust GC of sampled scenes.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field

from scenecomplete.errors import InputError
from scenecomplete.evaluation._checks import as_masks, as_meshes, as_plane, spawn
from scenecomplete.evaluation.grasps import (
    AnyOfScenes,
    CollisionScene,
    GraspCollisionResult,
    Grasps,
    GraspSamplerConfig,
    GripperConfig,
    grasp_collision,
    gripper_boxes,
    robust_grasps,
    sample_antipodal_grasps,
)
from scenecomplete.evaluation.matching import (
    Matching,
    mask_iou_matrix,
    match_by_centroids,
    match_by_masks,
    mesh_centroids,
)
from scenecomplete.evaluation.observation import (
    Interpenetration,
    ObservationMetrics,
    depth_disagreement,
    free_space_mask,
    interpenetration,
    observation_metrics,
)
from scenecomplete.evaluation.samples import sample_metrics, spearman
from scenecomplete.evaluation.surface import (
    MMDResult,
    SurfaceSamples,
    chamfer_distance,
    emd,
    matched_chamfer,
    matched_emd,
    mesh_chamfer,
    mesh_emd,
    mmd_emd,
    object_clouds,
    sample_surface,
)
from scenecomplete.evaluation.volume import (
    MeshOccupancy,
    VolumeIoU,
    contains,
    object_iou,
    per_object_iou,
    volume_iou,
)

__all__ = [
    "AnyOfScenes",
    "CollisionScene",
    "GraspCollisionResult",
    "GraspSamplerConfig",
    "Grasps",
    "GripperConfig",
    "Interpenetration",
    "MMDResult",
    "Matching",
    "MeshOccupancy",
    "MetricsConfig",
    "ObservationMetrics",
    "SurfaceSamples",
    "VolumeIoU",
    "chamfer_distance",
    "contains",
    "depth_disagreement",
    "emd",
    "free_space_mask",
    "grasp_collision",
    "gripper_boxes",
    "interpenetration",
    "mask_iou_matrix",
    "match_by_centroids",
    "match_by_masks",
    "matched_chamfer",
    "matched_emd",
    "mesh_centroids",
    "mesh_chamfer",
    "mesh_emd",
    "mmd_emd",
    "object_clouds",
    "object_iou",
    "observation_metrics",
    "per_object_iou",
    "robust_grasps",
    "sample_antipodal_grasps",
    "sample_metrics",
    "sample_surface",
    "scene_metrics",
    "spearman",
    "volume_iou",
]


class MetricsConfig(BaseModel):
    """Settings of :func:`scene_metrics` (defaults: the paper's metrics at ~2-4 s per scene)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_volume_samples: int = Field(1_000_000, ge=1, description="Uniform samples for the scene MIoU.")
    n_object_volume_samples: int = Field(100_000, ge=1, description="Uniform samples per matched pair's IoU.")
    n_surface_points: int = Field(2048, ge=1, description="Surface points per side for scene CD and EMD.")
    n_object_surface_points: int = Field(
        1024, ge=1, description="Surface points per object for per-object CD/EMD and MMD-EMD."
    )
    pairing: Literal["auto", "mask", "centroid"] = Field(
        "auto", description="How objects are paired: mask IoU, centroid distance, or masks when both given."
    )
    min_mask_iou: float = Field(0.1, gt=0, le=1, description="Least visible-mask IoU of a pair.")
    max_centroid_distance: float = Field(0.05, gt=0, description="Largest centroid distance of a pair, m.")
    require_closed: bool = Field(True, description="Reject open or inward-wound meshes (no inside).")
    gripper: GripperConfig = Field(default_factory=GripperConfig, description="Hand geometry for GC.")
    grasps: GraspSamplerConfig = Field(default_factory=GraspSamplerConfig, description="GC sampler settings.")
    compute_gc: bool = Field(True, description="Compute the grasp collision metric.")
    compute_mmd: bool = Field(True, description="Compute MMD-EMD (unpaired, per GT object).")


def _pairing(
    gt: list[trimesh.Trimesh],
    rec: list[trimesh.Trimesh],
    gt_masks: Any,
    recon_masks: Any,
    config: MetricsConfig,
) -> Matching:
    use_masks = config.pairing == "mask" or (
        config.pairing == "auto" and gt_masks is not None and recon_masks is not None
    )
    if use_masks:
        if gt_masks is None or recon_masks is None:
            raise InputError("gt_masks", "pairing='mask' needs both gt_masks and recon_masks")
        g = as_masks(gt_masks, "gt_masks")
        r = as_masks(recon_masks, "recon_masks", shape=g.shape[1:])
        if len(g) != len(gt):
            raise InputError("gt_masks", f"{len(g)} masks for {len(gt)} GT meshes")
        if len(r) != len(rec):
            raise InputError("recon_masks", f"{len(r)} masks for {len(rec)} reconstructed meshes")
        return match_by_masks(g, r, min_iou=config.min_mask_iou)
    return match_by_centroids(
        mesh_centroids(gt), mesh_centroids(rec), max_distance=config.max_centroid_distance
    )


def scene_metrics(
    gt_meshes: Sequence[trimesh.Trimesh],
    recon_meshes: Sequence[trimesh.Trimesh],
    table_plane: np.ndarray,
    *,
    gt_masks: Sequence[np.ndarray] | np.ndarray | None = None,
    recon_masks: Sequence[np.ndarray] | np.ndarray | None = None,
    recon_table_plane: np.ndarray | None = None,
    config: MetricsConfig | None = None,
    rng: int | np.random.Generator = 0,
) -> dict[str, Any]:
    """The paper's metrics for one scene, plus their per-object versions.

    Args:
        gt_meshes: GT objects placed in the camera frame, closed, metres; at least one.
        recon_meshes: reconstructed objects in the same frame, closed; may be empty.
        table_plane: ``(4,)`` GT table plane ``n . x + d = 0``, normal pointing up; used by GC
            (the table is part of both the reconstructed and the GT collision scene).
        gt_masks, recon_masks: ``(H, W)`` visible masks, one per mesh in the same order; when both
            are given (``pairing="auto"``) objects are paired by mask IoU, else by centroid.
        recon_table_plane: the reconstruction's own table estimate for GC (default: the GT one).
        config: sample counts, pairing, gripper.
        rng: seed or generator; each metric draws from its own child stream.

    Returns:
        A JSON-friendly dict:

        * ``miou``, ``miou_stderr``, ``miou_samples``: scene volume IoU of the unions.
        * ``cd`` (m², sum of both directional means of squared NN distances) and ``emd`` (m):
          scene level, the concatenated GT surfaces vs the concatenated reconstructed surfaces,
          ``n_surface_points`` per side.
        * ``mmd_emd`` (m): Achlioptas MMD, mean over GT objects of the least EMD to any
          reconstructed object (``n_object_surface_points`` per object); ``mmd_nearest``.
        * ``gc`` (%), ``gc_found``, ``gc_requested``, ``gc_colliding``: grasp collision.
        * ``pairing``, ``per_object`` (list of ``{gt_index, recon_index, match_score, iou,
          iou_stderr, cd, emd}`` for matched pairs), ``unmatched_gt``, ``unmatched_recon``, and
          their means ``iou_matched``, ``cd_matched``, ``emd_matched``.
        * ``timings_s``: seconds per metric.

        Metrics that need a reconstruction are NaN when there is none (``miou`` is 0).
    """
    config = config or MetricsConfig()
    gt = as_meshes(gt_meshes, "gt_meshes", require_closed=config.require_closed)
    rec = as_meshes(recon_meshes, "recon_meshes", allow_empty=True, require_closed=config.require_closed)
    plane = as_plane(table_plane, "table_plane")
    r_vol, r_obj_vol, r_surf, r_gt_obj, r_rec_obj, r_gc = spawn(rng, 6)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    matching = _pairing(gt, rec, gt_masks, recon_masks, config)
    timings["matching"] = time.perf_counter() - t

    t = time.perf_counter()
    miou = volume_iou(gt, rec, n_samples=config.n_volume_samples, rng=r_vol, require_closed=False)
    obj_iou = per_object_iou(
        gt, rec, matching.pairs, n_samples=config.n_object_volume_samples, rng=r_obj_vol, require_closed=False
    )
    timings["iou"] = time.perf_counter() - t

    out = _empty_row(miou, matching, config)
    per_cd: list[float] = []
    per_emd: list[float] = []
    if rec:
        per_cd, per_emd = _surface_rows(gt, rec, matching, config, (r_surf, r_gt_obj, r_rec_obj), out, timings)
        if config.compute_gc:
            t = time.perf_counter()
            gc = grasp_collision(
                gt, rec, plane, recon_table_plane=recon_table_plane, gripper=config.gripper, config=config.grasps,
                rng=r_gc, require_closed=False,
            )
            out.update(gc=gc.gc, gc_found=gc.n_found, gc_colliding=gc.n_colliding)
            timings["gc"] = time.perf_counter() - t
    out.update(_per_object_rows(matching, obj_iou, per_cd, per_emd))
    timings["total"] = sum(timings.values())
    out["timings_s"] = timings
    return out


def _empty_row(miou: VolumeIoU, matching: Matching, config: MetricsConfig) -> dict[str, Any]:
    """A scene's row before the surface and grasp metrics: those that need a reconstruction are NaN."""
    nan = float("nan")
    return {
        "miou": miou.iou,
        "miou_stderr": miou.stderr,
        "miou_samples": miou.n_samples,
        "cd": nan,
        "emd": nan,
        "mmd_emd": nan,
        "mmd_nearest": [],
        "gc": nan,
        "gc_found": 0,
        "gc_requested": config.grasps.n_grasps,
        "gc_colliding": 0,
        "pairing": matching.method,
        "unmatched_gt": list(matching.unmatched_gt),
        "unmatched_recon": list(matching.unmatched_recon),
    }


def _surface_rows(
    gt: list[trimesh.Trimesh],
    rec: list[trimesh.Trimesh],
    matching: Matching,
    config: MetricsConfig,
    streams: tuple[np.random.Generator, np.random.Generator, np.random.Generator],
    out: dict[str, Any],
    timings: dict[str, float],
) -> tuple[list[float], list[float]]:
    """Scene CD and EMD and MMD-EMD into ``out``; the matched pairs' CD and EMD returned."""
    r_surf, r_gt_obj, r_rec_obj = streams
    t = time.perf_counter()
    rs_gt, rs_rec = r_surf.spawn(2)
    a = sample_surface(gt, config.n_surface_points, rs_gt).points
    b = sample_surface(rec, config.n_surface_points, rs_rec).points
    out["cd"] = chamfer_distance(a, b)
    timings["cd"] = time.perf_counter() - t
    t = time.perf_counter()
    out["emd"] = emd(a, b)
    timings["emd"] = time.perf_counter() - t

    t = time.perf_counter()
    gt_clouds = object_clouds(gt, config.n_object_surface_points, r_gt_obj)
    rec_clouds = object_clouds(rec, config.n_object_surface_points, r_rec_obj)
    cache: dict[tuple[int, int], float] = {}
    per_cd = matched_chamfer(gt_clouds, rec_clouds, matching.pairs)
    per_emd = matched_emd(gt_clouds, rec_clouds, matching.pairs, cache=cache)
    if config.compute_mmd:
        mmd = mmd_emd(gt_clouds, rec_clouds, cache=cache)
        out["mmd_emd"] = mmd.mmd
        out["mmd_nearest"] = list(mmd.nearest)
    timings["object_surface"] = time.perf_counter() - t
    return per_cd, per_emd


def _per_object_rows(
    matching: Matching, obj_iou: Sequence[VolumeIoU], per_cd: list[float], per_emd: list[float]
) -> dict[str, Any]:
    """``per_object`` (one row per matched pair) and its means."""
    nan = float("nan")
    rows = [
        {
            "gt_index": i,
            "recon_index": j,
            "match_score": s,
            "iou": v.iou,
            "iou_stderr": v.stderr,
            "cd": per_cd[k] if per_cd else nan,
            "emd": per_emd[k] if per_emd else nan,
        }
        for k, ((i, j), s, v) in enumerate(zip(matching.pairs, matching.scores, obj_iou, strict=True))
    ]
    return {
        "per_object": rows,
        "iou_matched": float(np.mean([v.iou for v in obj_iou])) if obj_iou else nan,
        "cd_matched": float(np.mean(per_cd)) if per_cd else nan,
        "emd_matched": float(np.mean(per_emd)) if per_emd else nan,
    }
