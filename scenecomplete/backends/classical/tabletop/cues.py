"""Per-pixel cues the over-segmentation cuts along: depth jumps, concave creases and colour
edges, and the normals and connected components they are computed from.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.tabletop.params import TabletopParams


def denoised_depth(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 depth after a 5x5 median (speckle and quantisation steps), 0 where
    invalid. The median is used only where it stays close to the raw value: next to holes it
    is pulled towards the zeros."""
    raw = np.where(valid, depth, 0.0).astype(np.float32)
    median = cv2.medianBlur(raw, 5)
    keep = valid & (median > 0) & (np.abs(median - raw) < 0.01)
    return np.where(keep, median, raw).astype(np.float32)


def depth_edges(depth: np.ndarray, valid: np.ndarray, params: TabletopParams) -> np.ndarray:
    """``(H, W)`` bool: pixels where the depth jumps across their two neighbours (u or v).

    The threshold grows with depth (noise and the footprint of a pixel grow with it); a jump to
    a pixel without depth is unknown, not an edge.
    """
    edges = np.zeros(depth.shape, bool)
    threshold = np.maximum(params.depth_edge_abs, params.depth_edge_rel * depth)
    for axis in (0, 1):
        ahead = np.roll(depth, -1, axis)
        behind = np.roll(depth, 1, axis)
        both = valid & (ahead > 0) & (behind > 0)
        edges |= both & (np.abs(ahead - behind) > threshold)
        # A jump next to a hole still separates the two sides that do have depth.
        edges |= valid & (ahead > 0) & (np.abs(ahead - depth) > threshold)
        edges |= valid & (behind > 0) & (np.abs(behind - depth) > threshold)
    edges[[0, -1], :] = False
    edges[:, [0, -1]] = False
    return edges


def surface_normals(points: np.ndarray, weights: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit normals towards the camera from a smoothed point map.

    Points are averaged over a ``(2r+1)^2`` window of the pixels in ``weights`` (normalised box
    filter, so holes and other regions do not pull the average), then the normal is the cross
    product of central differences ``r`` pixels apart.

    Returns:
        ``(H, W, 3)`` float32 normals (zeros where undefined) and the ``(H, W, 3)`` smoothed points.
    """
    size = (2 * radius + 1, 2 * radius + 1)
    w = weights.astype(np.float32)
    count = cv2.boxFilter(w, -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    summed = cv2.boxFilter(points * w[..., None], -1, size, normalize=False, borderType=cv2.BORDER_CONSTANT)
    enough = weights & (count >= 0.3 * size[0] * size[1])
    smoothed = np.where(enough[..., None], summed / np.maximum(count, 1.0)[..., None], 0.0).astype(np.float32)

    r = radius
    du = np.zeros_like(smoothed)
    dv = np.zeros_like(smoothed)
    du[:, r:-r] = smoothed[:, 2 * r :] - smoothed[:, : -2 * r]
    dv[r:-r] = smoothed[2 * r :] - smoothed[: -2 * r]
    ok = np.zeros_like(enough)
    ok[r:-r, r:-r] = (
        enough[r:-r, r:-r]
        & enough[r:-r, 2 * r :]
        & enough[r:-r, : -2 * r]
        & enough[2 * r :, r:-r]
        & enough[: -2 * r, r:-r]
    )
    normals = np.cross(du, dv)
    length = np.linalg.norm(normals, axis=-1)
    ok &= length > 1e-12
    normals = np.where(ok[..., None], normals / np.maximum(length, 1e-12)[..., None], 0.0)
    # Orient towards the camera: the camera is at the origin, so n . x < 0.
    flip = np.einsum("hwc,hwc->hw", normals, smoothed) > 0
    normals[flip] *= -1
    return normals.astype(np.float32), smoothed


def concave_edges(normals: np.ndarray, points: np.ndarray, params: TabletopParams) -> np.ndarray:
    """``(H, W)`` bool: pixels on a concave crease (Stein et al.'s convexity criterion).

    Across a pixel, compare the normals ``k`` pixels before and after it (u, v and both
    diagonals): the crease is concave when ``(n_b - n_a) . (x_b - x_a) < 0`` and the normals
    differ by more than the angle. A convex crease (a box's edge) is not a cut.
    """
    k = params.normal_radius + 1
    cos_limit = np.cos(np.radians(params.concave_angle_deg))
    height, width = normals.shape[:2]
    edges = np.zeros((height, width), bool)
    defined = np.any(normals != 0, axis=-1)
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # a = pixel - k*(dv, du), b = pixel + k*(dv, du), over the interior that has both.
        sv, su = k * dv, k * du
        v0, v1 = k, height - k
        u0, u1 = k, width - k
        centre = (slice(v0, v1), slice(u0, u1))
        a = (slice(v0 - sv, v1 - sv), slice(u0 - su, u1 - su))
        b = (slice(v0 + sv, v1 + sv), slice(u0 + su, u1 + su))
        na, nb = normals[a], normals[b]
        both = defined[a] & defined[b]
        bent = np.einsum("hwc,hwc->hw", na, nb) < cos_limit
        closing = np.einsum("hwc,hwc->hw", nb - na, points[b] - points[a]) < 0
        edges[centre] |= both & bent & closing
    return edges


def colour_edges(lab: np.ndarray, threshold: float) -> np.ndarray:
    """``(H, W)`` bool: pixels whose neighbours (u or v) differ by more than ``threshold`` in
    Lab (lightness at 0.7 weight: shading changes lightness more than hue).

    Two spans: the neighbours 1 pixel away for sharp edges, and 2 pixels away (against 1.5x the
    threshold) for edges the optics or the blur spread over a few pixels.
    """
    weights = np.array([0.7, 1.0, 1.0], np.float32)
    edges = np.zeros(lab.shape[:2], bool)
    for step, limit in ((1, threshold), (2, 1.5 * threshold)):
        for axis in (0, 1):
            difference = (np.roll(lab, -step, axis) - np.roll(lab, step, axis)) * weights
            edges |= np.einsum("hwc,hwc->hw", difference, difference) > limit**2
    return edges


def label_components(mask: np.ndarray, *, min_pixels: int, connectivity: int = 4) -> np.ndarray:
    """``(H, W)`` int32 labels of the connected components of ``mask`` (0 = none); components
    under ``min_pixels`` are left unlabelled (for the nearest-region fill)."""
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=connectivity)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_pixels
    keep[0] = False
    relabel = np.zeros(count, np.int32)
    relabel[keep] = np.arange(1, keep.sum() + 1, dtype=np.int32)
    return relabel[labels]


def fill_nearest(labels: np.ndarray, where: np.ndarray, max_distance: float) -> np.ndarray:
    """Give every unlabelled pixel of ``where`` within ``max_distance`` pixels of a labelled one
    the label of its nearest labelled pixel (edge bands are a few pixels wide; a speck further
    away belongs to nothing)."""
    if labels.max() == 0:
        return labels
    holes = where & (labels == 0)
    if not holes.any():
        return labels
    distance, (iv, iu) = ndimage.distance_transform_edt(labels == 0, return_indices=True)
    holes &= distance <= max_distance
    filled = labels.copy()
    filled[holes] = labels[iv[holes], iu[holes]]
    return filled
