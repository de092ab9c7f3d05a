"""Bridging: pieces of one object that a nearer object cuts apart are joined.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.merge import colour_distance
from scenecomplete.backends.classical.tabletop.params import TabletopParams
from scenecomplete.geometry.union_find import UnionFind


def bridge_occlusions(
    labels: np.ndarray,
    points: np.ndarray,
    valid: np.ndarray,
    unlike_table: np.ndarray,
    rgb: np.ndarray,
    focal_px: float,
    gap_px: int,
    params: TabletopParams,
) -> np.ndarray:
    """Join the pieces of an object that a nearer object cuts in two.

    A fork lying across a box leaves two box regions that touch nowhere. Two regions that do
    not touch are one object when their colours are alike, they come within ``gap_px`` of each
    other in the image, what lies on the way between them is another object in front of them
    (or has no depth) rather than visible table, and their ends facing each other are close in
    3D (about the gap seen at their depth, plus 1.5 cm).
    """
    count = int(labels.max())
    if count < 2 or gap_px < 1:
        return labels
    flat = labels.ravel()
    area = np.bincount(flat, minlength=count + 1).astype(np.float64)
    mean_rgb = (
        np.stack(
            [np.bincount(flat, weights=rgb[..., c].ravel().astype(np.float64), minlength=count + 1) for c in range(3)],
            1,
        )
        / np.maximum(area, 1)[:, None]
    )
    boxes = ndimage.find_objects(labels)
    touching: set[tuple[int, int]] = set()
    for first, second in ((np.s_[:, :-1], np.s_[:, 1:]), (np.s_[:-1, :], np.s_[1:, :])):
        la, lb = labels[first], labels[second]
        across = (la != lb) & (la > 0) & (lb > 0)
        touching.update(zip(np.minimum(la[across], lb[across]).tolist(), np.maximum(la[across], lb[across]).tolist(), strict=True))

    joined = UnionFind(count + 1)
    for a in range(1, count + 1):
        for b in range(a + 1, count + 1):
            box_a, box_b = boxes[a - 1], boxes[b - 1]
            if box_a is None or box_b is None or (a, b) in touching or joined.same(a, b):
                continue
            apart_v = max(box_a[0].start, box_b[0].start) - min(box_a[0].stop, box_b[0].stop)
            apart_u = max(box_a[1].start, box_b[1].start) - min(box_a[1].stop, box_b[1].stop)
            if max(apart_v, apart_u) > gap_px:
                continue
            if colour_distance(mean_rgb[a], mean_rgb[b]) >= params.colour_merge:
                continue
            if _cut_apart(labels, a, b, box_a, box_b, points, valid, unlike_table, focal_px, gap_px):
                joined.union(a, b)
    roots = joined.roots()
    _, compact = np.unique(roots, return_inverse=True)
    return compact.astype(np.int32)[labels]


def _cut_apart(
    labels: np.ndarray,
    a: int,
    b: int,
    box_a: tuple[slice, slice],
    box_b: tuple[slice, slice],
    points: np.ndarray,
    valid: np.ndarray,
    unlike_table: np.ndarray,
    focal_px: float,
    gap_px: int,
) -> bool:
    """Whether regions ``a`` and ``b`` (of ``(H, W)`` ``labels``, within their bounding boxes)
    are one object that something in front cuts in two: they come within ``gap_px``, no table
    shows between them, their facing ends are close in 3D (``(H, W, 3)`` points), and what lies
    between is nearer than they are."""
    height_px, width_px = labels.shape
    # The window where the two regions and the way between them lie.
    v0, v1 = min(box_a[0].start, box_b[0].start), max(box_a[0].stop, box_b[0].stop)
    u0, u1 = min(box_a[1].start, box_b[1].start), max(box_a[1].stop, box_b[1].stop)
    window = (slice(max(0, v0 - 2), min(height_px, v1 + 2)), slice(max(0, u0 - 2), min(width_px, u1 + 2)))
    local = labels[window]
    in_a, in_b = local == a, local == b
    to_a, to_b = _distance_to(in_a), _distance_to(in_b)
    nearest = float(to_a[in_b].min())
    if nearest > gap_px:
        return False
    # The way between: pixels on (nearly) shortest paths from one region to the other.
    between = (to_a + to_b <= nearest + max(2.0, 0.25 * nearest)) & ~in_a & ~in_b
    local_valid = valid[window]
    # Table seen between them, by height and by colour: the low inside of a white bowl
    # lies at the table's height too, but it is not of the table's colour.
    seen_table = between & (local == 0) & local_valid & ~unlike_table[window]
    if nearest > 3 and seen_table.sum() > 0.2 * max(1, between.sum()):
        return False  # table shows between them: two objects side by side (a crack of a
        # pixel or two is an edge artefact: mixed pixels, a thin part below the threshold)
    # The ends facing each other, and where each would continue behind the occluder.
    end_a = in_a & local_valid & (to_b <= nearest + gap_px / 2)
    end_b = in_b & local_valid & (to_a <= nearest + gap_px / 2)
    if end_a.sum() < 5 or end_b.sum() < 5:
        return False
    point_a = np.median(points[window][end_a], axis=0)
    point_b = np.median(points[window][end_b], axis=0)
    depth = 0.5 * (point_a[2] + point_b[2])
    if np.linalg.norm(point_a - point_b) > 1.5 * (nearest + gap_px) * depth / focal_px + 0.015:
        return False
    occluder = between & (local > 0) & local_valid
    # What lies between must be in front of them, or it cannot have cut one object in two.
    return not (occluder.any() and np.median(points[window][occluder][:, 2]) > max(point_a[2], point_b[2]) + 0.005)


def _distance_to(region: np.ndarray) -> np.ndarray:
    return cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, 5)
