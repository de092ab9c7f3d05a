"""Pairing reconstructed objects with ground-truth objects, one-to-one.

Two criteria, both solved as a linear assignment (Hungarian, ``scipy.optimize.
linear_sum_assignment``) followed by a threshold:

* :func:`match_by_masks`: 2D IoU of the *visible* masks (the reconstruction's segmentation mask
  against the GT visible mask), maximising the total IoU; pairs below ``min_iou`` (0.1) are
  dropped. This is the default when both sets of masks exist: it is what the pipeline actually
  segmented, independent of how well the 3D shape came out.
* :func:`match_by_centroids`: 3D distance between object centroids (metres), minimising the
  total distance; pairs farther apart than ``max_distance`` are dropped. For when there are no
  masks (e.g. reconstructions from another system).

Entries that cannot be paired (below the IoU threshold / beyond the distance) are given a
prohibitive cost before solving, so the assignment never trades a valid pair for an invalid one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import linear_sum_assignment

from scenecomplete.evaluation._checks import as_masks, as_meshes, as_points, positive


@dataclass(frozen=True)
class Matching:
    """A one-to-one pairing of GT objects (rows) and reconstructed objects (columns).

    Attributes:
        pairs: ``(gt_index, recon_index)`` pairs, sorted by ``gt_index``.
        scores: per pair, the mask IoU (``method == "mask_iou"``) or the centroid distance in
            metres (``method == "centroid"``).
        unmatched_gt: GT indices with no partner, ascending.
        unmatched_recon: reconstruction indices with no partner, ascending.
        method: ``"mask_iou"`` or ``"centroid"``.
    """

    pairs: tuple[tuple[int, int], ...]
    scores: tuple[float, ...]
    unmatched_gt: tuple[int, ...]
    unmatched_recon: tuple[int, ...]
    method: str


def mask_iou_matrix(gt_masks: np.ndarray, recon_masks: np.ndarray) -> np.ndarray:
    """``(G, R)`` IoU of every GT mask with every reconstruction mask (0 where both are empty).

    Args:
        gt_masks: ``(G, H, W)`` bool (or a list of ``(H, W)``).
        recon_masks: ``(R, H, W)`` bool, the same ``H, W``.
    """
    g = as_masks(gt_masks, "gt_masks")
    r = as_masks(recon_masks, "recon_masks", shape=g.shape[1:])
    gf = g.reshape(len(g), -1).astype(np.float32)
    rf = r.reshape(len(r), -1).astype(np.float32)
    inter = gf @ rf.T
    union = gf.sum(axis=1)[:, None] + rf.sum(axis=1)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou.astype(np.float64)


def _assign(score: np.ndarray, valid: np.ndarray, maximise: bool, method: str) -> Matching:
    n_gt, n_rec = score.shape
    pairs: list[tuple[int, int]] = []
    scores: list[float] = []
    if n_gt and n_rec and valid.any():
        finite = score[valid]
        big = (np.abs(finite).max() + 1.0) * (n_gt + n_rec + 1)
        cost = np.where(valid, -score if maximise else score, big)
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols, strict=True):
            if valid[i, j]:
                pairs.append((int(i), int(j)))
                scores.append(float(score[i, j]))
    got_gt = {i for i, _ in pairs}
    got_rec = {j for _, j in pairs}
    return Matching(
        pairs=tuple(pairs),
        scores=tuple(scores),
        unmatched_gt=tuple(i for i in range(n_gt) if i not in got_gt),
        unmatched_recon=tuple(j for j in range(n_rec) if j not in got_rec),
        method=method,
    )


def match_by_masks(gt_masks: np.ndarray, recon_masks: np.ndarray, *, min_iou: float = 0.1) -> Matching:
    """Pair objects by visible-mask IoU (Hungarian on ``-IoU``), keeping pairs with IoU ≥ ``min_iou``.

    Args:
        gt_masks: ``(G, H, W)`` GT visible masks.
        recon_masks: ``(R, H, W)`` masks of the reconstructed objects, same image.
        min_iou: smallest IoU for a valid pair, in (0, 1].
    """
    min_iou = positive(min_iou, "min_iou")
    iou = mask_iou_matrix(gt_masks, recon_masks)
    return _assign(iou, iou >= min_iou, maximise=True, method="mask_iou")


def mesh_centroids(meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """``(K, 3)`` area-weighted surface centroids (metres) of the meshes (robust for open meshes)."""
    ms = as_meshes(meshes, "meshes", allow_empty=True)
    return np.array([m.centroid for m in ms], dtype=np.float64).reshape(-1, 3)


def match_by_centroids(
    gt_centroids: np.ndarray, recon_centroids: np.ndarray, *, max_distance: float = 0.05
) -> Matching:
    """Pair objects by 3D centroid distance (Hungarian on distance), keeping pairs ≤ ``max_distance``.

    Args:
        gt_centroids: ``(G, 3)`` metres (e.g. :func:`mesh_centroids` of the GT meshes).
        recon_centroids: ``(R, 3)`` metres, same frame.
        max_distance: largest centroid distance of a valid pair, metres.
    """
    max_distance = positive(max_distance, "max_distance")
    g = as_points(gt_centroids, "gt_centroids", min_count=0)
    r = as_points(recon_centroids, "recon_centroids", min_count=0)
    dist = np.linalg.norm(g[:, None, :] - r[None, :, :], axis=-1)
    return _assign(dist, dist <= max_distance, maximise=False, method="centroid")
