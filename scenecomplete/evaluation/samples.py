"""Metrics of a set of sampled scenes: coverage of the truth, diversity, fidelity, calibration.

In the manner of probabilistic shape completion (Wu et al., ECCV 2020, "Multimodal shape
completion via conditional GANs": minimal matching distance, total mutual difference and
unidirectional Hausdorff distance), for ``N`` complete scenes of one frame, each a list of
placed closed meshes in the same object order (sample 0 being the top-1 scene):

- **best of N**: the highest scene MIoU and the lowest scene CD among the samples (each is the
  oracle pick of one sample, not a mix of objects across samples);
- **diversity**: per object, the mean pairwise volume-IoU distance ``1 - IoU`` between the
  samples' meshes of that object, averaged over objects;
- **fidelity**: each sample's free-space violation (share of its volume the camera saw empty)
  and depth disagreement (:func:`.observation.depth_disagreement`), their means over the
  samples beside the top-1's;
- **calibration pairs**: per matched object, its predicted uncertainty beside ``1 - IoU`` of
  its top-1 mesh with the ground truth; :func:`spearman` ranks them over a whole benchmark;
- **robust GC**: GC of grasps that collide with none of the samples (:func:`.grasps.robust_grasps`)
  beside GC of grasps planned on the top-1 scene alone, from the same random stream.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

from scenecomplete.evaluation._checks import as_meshes, as_plane, spawn
from scenecomplete.evaluation.grasps import GraspSamplerConfig, GripperConfig, grasp_collision
from scenecomplete.evaluation.matching import match_by_masks
from scenecomplete.evaluation.observation import depth_disagreement, observation_metrics
from scenecomplete.evaluation.surface import chamfer_distance, sample_surface
from scenecomplete.evaluation.volume import MeshOccupancy, object_iou, volume_iou
from scenecomplete.model import CameraIntrinsics

_GRID = 32
"""Cells along an object's longest side for the pairwise IoU of its samples."""


def sample_metrics(
    gt_meshes: Sequence[trimesh.Trimesh],
    gt_masks: np.ndarray,
    table_plane: np.ndarray,
    samples: Sequence[Sequence[trimesh.Trimesh]],
    recon_masks: np.ndarray,
    uncertainty: Sequence[float],
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    n_volume_samples: int = 200_000,
    gripper: GripperConfig | None = None,
    grasps: GraspSamplerConfig | None = None,
    rng: int | np.random.Generator = 0,
) -> dict[str, Any]:
    """The sample rows of one scene (module docstring); JSON-friendly.

    Args:
        gt_meshes: GT objects placed in the camera frame; gt_masks ``(G, H, W)`` their masks.
        table_plane: ``(4,)`` GT table plane, normal up.
        samples: ``N`` scenes, each ``M`` placed closed meshes in the order of ``recon_masks``.
        recon_masks: ``(M, H, W)`` the reconstructed objects' visible masks.
        uncertainty: ``(M,)`` each object's predicted uncertainty.
        depth: ``(H, W)`` observed depth, metres (0 / NaN = none); intrinsics: its camera.
    """
    gt = as_meshes(gt_meshes, "gt_meshes", require_closed=False)
    scenes = [as_meshes(s, f"samples[{k}]", require_closed=False) for k, s in enumerate(samples)]
    plane = as_plane(table_plane, "table_plane")
    r_vol, r_surf, r_fid, r_gc = spawn(rng, 4)
    clean = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    ious, cds = [], []
    for scene in scenes:
        ious.append(volume_iou(gt, scene, n_samples=n_volume_samples, rng=r_vol, require_closed=False).iou)
        rs_gt, rs_rec = r_surf.spawn(2)
        cds.append(chamfer_distance(sample_surface(gt, 2048, rs_gt).points, sample_surface(scene, 2048, rs_rec).points))
    fidelity = [_fidelity(clean, intrinsics, recon_masks, scene, r_fid) for scene in scenes]
    gc_config = grasps or GraspSamplerConfig()
    gc_seed = int(r_gc.integers(2**31))  # one stream for both: the same candidates, filtered or not
    top_gc = grasp_collision(gt, scenes[0], plane, gripper=gripper, config=gc_config, rng=gc_seed, require_closed=False)
    robust = grasp_collision(gt, scenes[0], plane, gripper=gripper, config=gc_config, rng=gc_seed,
                             require_closed=False, sample_meshes=scenes)
    return {
        "samples": len(scenes),
        "sample_miou": [float(v) for v in ious],
        "sample_cd": [float(v) for v in cds],
        "best_of_n_miou": float(np.max(ious)),
        "best_of_n_cd": float(np.min(cds)),
        "diversity": _diversity(scenes),
        "free_space": [f[0] for f in fidelity],
        "depth_disagreement": [f[1] for f in fidelity],
        "calibration": _calibration_pairs(gt, gt_masks, scenes[0], recon_masks, uncertainty),
        "gc_top1": top_gc.gc,
        "gc_robust": robust.gc,
        "gc_robust_found": robust.n_found,
    }


def _fidelity(
    clean: np.ndarray, intrinsics: CameraIntrinsics, masks: np.ndarray, scene: list[trimesh.Trimesh], rng
) -> tuple[float, float]:
    """One sample's free-space violation (share of its volume) and depth disagreement (m)."""
    metrics = observation_metrics(clean, intrinsics, masks, scene, n_samples=100_000, rng=rng.spawn(1)[0])
    return float(metrics.free_space_fraction), float(depth_disagreement(clean, intrinsics, masks, scene)[0])


def _diversity(scenes: Sequence[Sequence[trimesh.Trimesh]]) -> float:
    """Mean over objects of the mean pairwise ``1 - IoU`` of its meshes across the samples."""
    if len(scenes) < 2:
        return 0.0
    distances = []
    for index in range(len(scenes[0])):
        meshes = [scene[index] for scene in scenes]
        low = np.min([m.bounds[0] for m in meshes], axis=0)
        high = np.max([m.bounds[1] for m in meshes], axis=0)
        voxel = float(np.max(high - low)) / _GRID
        axes = [np.arange(low[d] + voxel / 2, high[d], voxel) for d in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        inside = np.stack([MeshOccupancy(m).contains(grid) for m in meshes])
        pairs = [
            1.0 - (inside[a] & inside[b]).sum() / max(1, (inside[a] | inside[b]).sum())
            for a in range(len(meshes))
            for b in range(a + 1, len(meshes))
        ]
        distances.append(float(np.mean(pairs)))
    return float(np.mean(distances))


def _calibration_pairs(
    gt: list[trimesh.Trimesh],
    gt_masks: np.ndarray,
    top: list[trimesh.Trimesh],
    recon_masks: np.ndarray,
    uncertainty: Sequence[float],
) -> list[dict[str, float]]:
    """Per matched object: its uncertainty and ``1 - IoU`` of its top-1 mesh with the truth."""
    pairs = []
    for gt_index, recon_index in match_by_masks(gt_masks, recon_masks).pairs:
        iou = object_iou(gt[gt_index], top[recon_index], n_samples=50_000, require_closed=False).iou
        pairs.append({"uncertainty": float(uncertainty[recon_index]), "error": float(1.0 - iou)})
    return pairs


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation of two equally long sequences (average ranks for ties)."""
    from scipy.stats import spearmanr

    if len(x) < 3:
        return float("nan")
    return float(spearmanr(np.asarray(x, dtype=float), np.asarray(y, dtype=float)).statistic)
