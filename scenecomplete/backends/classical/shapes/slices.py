"""Footprints on the voxel grid: 2D convex hulls rasterised into grid layers.

Shared by the families that build a shape slice by slice (extrusion, symmetry): a slice's
footprint is the convex hull of the points' ``(x, y)`` in it, drawn into the ``(nx, ny)`` cells
of the grid.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from scenecomplete.backends.classical.shapes.volume import VoxelGrid

_SUBPIXEL_BITS = 4


def hull_vertices(xy: np.ndarray) -> np.ndarray:
    """The ``(M, 2)`` convex hull vertices of ``(N, 2)`` points (all of them when degenerate)."""
    if len(xy) < 3:
        return xy
    try:
        return xy[ConvexHull(xy).vertices]
    except QhullError:
        return xy


def hull_footprint(xy: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """``(nx, ny)`` bool cells whose centres lie in the convex hull of ``(N, 2)`` frame ``(x, y)``.

    Fewer than 3 points, or collinear ones, give the cells they fall in (a degenerate hull).
    """
    cells = np.zeros(grid.shape[:2], np.uint8)
    if len(xy) == 0:
        return cells.astype(bool)
    # Image coordinates: column = y index, row = x index, fractional, in fixed point.
    ij = (np.asarray(xy, dtype=np.float64) - grid.origin[:2]) / grid.voxel
    if len(ij) >= 3:
        try:
            hull = ij[ConvexHull(ij).vertices]
        except QhullError:
            hull = None
        if hull is not None:
            polygon = np.round(hull[:, ::-1] * (1 << _SUBPIXEL_BITS)).astype(np.int32)
            cv2.fillConvexPoly(cells, polygon, 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_BITS)
    idx = np.round(ij).astype(int)
    inside = (idx[:, 0] >= 0) & (idx[:, 0] < grid.shape[0]) & (idx[:, 1] >= 0) & (idx[:, 1] < grid.shape[1])
    cells[idx[inside, 0], idx[inside, 1]] = 1
    return cells.astype(bool)


def stacked_hulls(points: np.ndarray, grid: VoxelGrid, *, window: float, cumulative: bool) -> np.ndarray:
    """``(nx, ny, nz)`` bool: per grid layer, the hull footprint of the points near its height.

    Args:
        points: ``(N, 3)`` frame points.
        grid: the voxel grid.
        window: half-height, metres, of the slab of points that shapes a layer's footprint.
        cumulative: if True a layer's footprint is the hull of every point at or above it
            (objects widen downwards, as a resting object does above its widest section);
            otherwise only its slab's points count.

    Layers between the table and the lowest populated slab copy that slab's footprint (the
    object rests on the table); layers above the top stay empty; gaps between populated slabs
    take the footprint of the nearest populated layer above.
    """
    _, _, zs = grid.axes()
    occupancy = np.zeros(grid.shape, bool)
    heights = points[:, 2]
    order = np.argsort(-heights)
    sorted_points, sorted_heights = points[order], heights[order]
    last: np.ndarray | None = None
    # The hull of everything above a layer is the hull of the layer above's hull and the new
    # points, so the cumulative hulls cost one small hull per layer.
    above = np.zeros((0, 2))
    taken = 0
    for k in range(len(zs) - 1, -1, -1):
        z = zs[k]
        if cumulative:
            count = int(np.searchsorted(-sorted_heights, -(z - window), side="right"))
            above = hull_vertices(np.concatenate([above, sorted_points[taken:count, :2]]))
            taken = count
            chosen = above
        else:
            chosen = points[np.abs(heights - z) <= window, :2]
        if len(chosen) >= 3:
            last = hull_footprint(chosen, grid)
        if last is not None and z <= sorted_heights[0] + 0.5 * grid.voxel:
            occupancy[:, :, k] = last
    return occupancy
