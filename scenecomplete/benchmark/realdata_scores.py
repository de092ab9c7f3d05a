"""The per-frame scores of the real-frame benchmark (:mod:`scenecomplete.benchmark.realdata`):
the reference points a frame is judged against, coverage and far pieces, the count, the
agreement of the masks, and the distances they rest on; see docs/realdata.md."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

from scenecomplete.benchmark.realdata_truth import FrameTruth
from scenecomplete.evaluation.matching import mask_iou_matrix, match_by_masks
from scenecomplete.evaluation.volume import MeshOccupancy
from scenecomplete.geometry.camera import backproject
from scenecomplete.geometry.plane import plane_basis, signed_distance
from scenecomplete.model import CameraIntrinsics

SURFACE_TOL = 0.005
"""Metres: an observed point within this distance of a reconstructed surface is covered."""
FAR_DISTANCE = 0.03
"""Metres: a piece with no reference point this close to its surface is a far piece."""
OVERSIZE_EXTENT = 0.45
"""Metres: no tabletop object this benchmark expects is longer than this (OBB edge)."""
TABLE_BAND = (0.01, 0.40)
"""Metres above the table plane that the table-band reference takes as object points."""
TABLE_INLIER_DISTANCE = 0.01
"""Metres from the plane within which a pixel counts as the table's own surface."""
TABLE_MARGIN = -0.01
"""Metres the table's footprint hull is grown by before testing "over the table" (negative:
shrunk, so that a curtain or wall hanging at the table's edge, whose drop lies on the hull's
boundary, is not taken for objects)."""
MAX_REFERENCE_POINTS = 20_000
"""Reference points kept per frame (a fixed random subset; a share of 20k has a standard error
under 0.4 %), so a 1280x720 frame of many pieces stays cheap to score."""
VOLUME_SAMPLES = 200_000
"""Uniform samples for the free-space and below-table volumes (standard error ~0.2 % of the box)."""
MASK_MIN_IOU = 0.1
"""Smallest IoU at which a predicted mask counts as matching a ground-truth instance."""


def count_ok(pieces: int, counted: int | None) -> bool | None:
    """``|pieces - counted| <= max(1, 0.25 counted)``; None when the frame has no count."""
    if counted is None:
        return None
    return abs(pieces - counted) <= max(1.0, 0.25 * counted)


def table_band_mask(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    plane: np.ndarray,
    *,
    band: tuple[float, float] = TABLE_BAND,
    inlier_distance: float = TABLE_INLIER_DISTANCE,
    margin: float = TABLE_MARGIN,
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose point is ``band`` metres above the table and over it, in
    8-connected pieces that do not go on above the band (a curtain or a wall over the table).

    The table's own surface is the largest 8-connected region of pixels within
    ``inlier_distance`` of ``plane`` (one region, so a distant floor patch or a wall's foot
    that happens to touch the plane does not stretch it). "Over the table" means that a point's
    drop onto the plane falls inside the convex hull of that region's drops, each hull edge
    moved out by ``margin``.

    Args:
        depth: ``(H, W)`` metres, non-positive / non-finite = no measurement.
        intrinsics: the camera of ``depth``.
        plane: ``(4,)`` camera-frame ``n . x + d = 0``, ``n`` pointing up towards the objects.
        band: (low, high) heights above the plane, metres.
        inlier_distance: metres; the table surface's thickness either side of the plane.
        margin: metres the footprint hull is grown by.
    """
    import cv2
    from scipy.spatial import ConvexHull, QhullError

    plane = np.asarray(plane, dtype=np.float64)
    plane = plane / np.linalg.norm(plane[:3])
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape, dtype=bool)
    v, u = np.nonzero(valid)
    if len(v) == 0:
        return out
    points = backproject(depth, intrinsics)  # row-major over valid pixels, as (v, u)
    height = signed_distance(points, plane)
    inlier = np.zeros(depth.shape, dtype=np.uint8)
    inlier[v, u] = np.abs(height) < inlier_distance
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(inlier, connectivity=8)
    if n_labels < 2:
        return out
    table_label = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    table = labels[v, u] == table_label
    basis = plane_basis(plane[:3])
    flat = points @ basis  # (N, 2) drops onto the plane, in-plane coordinates
    try:
        hull = ConvexHull(flat[table])
    except (QhullError, ValueError):  # fewer than three or collinear table pixels: no footprint
        return out
    # qhull's facet equations have unit normals: a @ x + b <= 0 inside, so <= margin grows it.
    over = np.all(flat @ hull.equations[:, :2].T + hull.equations[:, 2] <= margin, axis=1)
    keep = over & (height >= band[0]) & (height <= band[1])
    out[v[keep], u[keep]] = True
    # What goes on above the band (a curtain, a wall, a person over the table) is not an object
    # point even in its lower part: drop the band's pieces that touch it.
    higher = np.zeros(depth.shape, dtype=np.uint8)
    higher[v[over & (height > band[1])], u[over & (height > band[1])]] = 1
    if higher.any():
        n_pieces, pieces = cv2.connectedComponents(out.astype(np.uint8), connectivity=8)
        touching = np.unique(pieces[cv2.dilate(higher, np.ones((3, 3), np.uint8)).astype(bool)])
        out &= ~np.isin(pieces, touching[touching > 0])
    return out


def piece_distances(points: np.ndarray, meshes: Sequence[trimesh.Trimesh], horizon: float = FAR_DISTANCE) -> np.ndarray:
    """``(M, N)`` unsigned distance, metres, from each of ``N`` points to each of ``M`` surfaces.

    Only distances up to ``horizon`` are exact: a point outside a mesh's bounding box grown by
    ``horizon`` is farther than that from its surface and gets ``inf`` without a query, which
    keeps a frame of many pieces as cheap as one piece.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full((len(meshes), len(points)), np.inf)
    for i, mesh in enumerate(meshes):
        lo, hi = np.asarray(mesh.bounds) + np.array([[-horizon], [horizon]])
        near = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
        if len(near):
            out[i, near] = MeshOccupancy(mesh).distance(points[near])
    return out


def coverage_of(distances: np.ndarray, tol: float = SURFACE_TOL) -> float:
    """Share of points (columns of ``(M, N)`` ``distances``) within ``tol`` of any surface.

    NaN without points; 0 with points but no surface.
    """
    if distances.shape[1] == 0:
        return float("nan")
    if distances.shape[0] == 0:
        return 0.0
    return float(np.mean(distances.min(axis=0) <= tol))


def far_piece_indices(distances: np.ndarray, far: float = FAR_DISTANCE) -> list[int]:
    """Rows of ``(M, N)`` ``distances`` with no point within ``far`` metres: pieces that
    explain nothing the frame shows (every piece is far when there are no points)."""
    if distances.shape[1] == 0:
        return list(range(distances.shape[0]))
    return [int(i) for i in np.flatnonzero(~(distances.min(axis=1) <= far))]


def largest_extent(mesh: trimesh.Trimesh) -> float:
    """Metres: the longest edge of the mesh's minimum-volume oriented bounding box.

    Oriented rather than axis-aligned, so the number does not depend on the yaw of a frame the
    table plane leaves free.
    """
    return float(np.max(mesh.bounding_box_oriented.primitive.extents))


def instance_agreement(instance: np.ndarray, predicted: np.ndarray, *, min_iou: float = MASK_MIN_IOU) -> dict[str, Any]:
    """Predicted masks against an instance image, one to one (Hungarian on IoU).

    Args:
        instance: ``(H, W)`` int, 0 background, 1..N objects (absent labels are skipped).
        predicted: ``(R, H, W)`` bool.
        min_iou: smallest IoU of a match.

    Returns:
        ``mean_iou`` (over the ground-truth instances; an unmatched one counts 0), ``per_instance``
        IoUs, ``unmatched_predicted`` (predicted masks matching no instance) and the counts.
    """
    labels = [int(k) for k in np.unique(instance) if k > 0]
    gt = np.stack([instance == k for k in labels]) if labels else np.zeros((0, *instance.shape), bool)
    result: dict[str, Any] = {"kind": "instance", "gt_instances": len(labels), "predicted": int(len(predicted))}
    if not labels:
        result.update(mean_iou=float("nan"), per_instance=[], unmatched_predicted=int(len(predicted)))
        return result
    per_instance = np.zeros(len(labels))
    unmatched = int(len(predicted))
    if len(predicted):
        matching = match_by_masks(gt, predicted, min_iou=min_iou)
        for (g, _), score in zip(matching.pairs, matching.scores, strict=True):
            per_instance[g] = score
        unmatched = len(matching.unmatched_recon)
    result.update(mean_iou=float(per_instance.mean()), per_instance=per_instance.tolist(), unmatched_predicted=unmatched)
    return result


def foreground_agreement(foreground: np.ndarray, predicted: np.ndarray) -> dict[str, Any]:
    """IoU of the union of ``(R, H, W)`` predicted masks with a ``(H, W)`` foreground mask."""
    union = np.any(predicted, axis=0) if len(predicted) else np.zeros(foreground.shape, bool)
    iou = float(mask_iou_matrix(foreground[None], union[None])[0, 0])
    return {"kind": "foreground", "iou": iou, "predicted": int(len(predicted))}


def reference_mask(
    truth: FrameTruth,
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    plane: np.ndarray | None,
    pipeline_masks: np.ndarray,
) -> tuple[np.ndarray, str]:
    """``(H, W)`` bool pixels of the frame's object points, and which reference gave them:
    ``gt_instance``, ``gt_foreground``, ``table_band`` or ``pipeline_masks`` (the last only when
    there is neither a ground-truth mask nor a table, so it is flagged in the record)."""
    if truth.instance is not None:
        return truth.instance > 0, "gt_instance"
    if truth.foreground is not None:
        return truth.foreground, "gt_foreground"
    if plane is not None:
        return table_band_mask(depth, intrinsics, plane), "table_band"
    union = np.any(pipeline_masks, axis=0) if len(pipeline_masks) else np.zeros(depth.shape, bool)
    return union, "pipeline_masks"


def reference_points(depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *, limit: int = MAX_REFERENCE_POINTS) -> np.ndarray:
    """``(N, 3)`` camera-frame points (metres) of valid depth under ``mask``, at most ``limit``
    (a fixed random subset, so the same frame gives the same points)."""
    points = backproject(depth, intrinsics, mask)
    if len(points) > limit:
        points = points[np.sort(np.random.default_rng(0).choice(len(points), limit, replace=False))]
    return points
