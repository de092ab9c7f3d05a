"""The floor under an object in its support frame: the table (height 0), or the objects it is
stacked on, found from their points (:func:`floor_heights`, used by
:func:`~scenecomplete.backends.classical.shapes.volume.observe`)."""

from __future__ import annotations

import numpy as np

from scenecomplete.backends.classical.shapes.grid import VoxelGrid


def floor_heights(
    local: np.ndarray, others_local: np.ndarray, other_labels: np.ndarray | None, observed: np.ndarray, grid: VoxelGrid
) -> np.ndarray:
    """``(nx, ny)`` floor height: the table, or what the other objects' points hold up."""
    supports = others_local
    if other_labels is not None:
        supports = others_local[_could_carry(local, others_local, np.asarray(other_labels))]
    return np.maximum(_floor_under(observed, others_local, grid), _support_height(local, supports))


def _could_carry(points: np.ndarray, others: np.ndarray, labels: np.ndarray, *, slack: float = 0.01) -> np.ndarray:
    """``(M,)`` bool: the other points whose object could carry this one.

    Whatever carries an object lies under it, so its top (98th percentile height) is below the
    object's top (give or take ``slack``, for a banana draped over a ball): a neighbour that
    reaches higher stands beside it, whatever part of it shows near the object's footprint
    (the side of a ball in front of a flat box whose foot it hides). The carrier's top may be
    above the object's bottom: a leaning or draped object.
    """
    top = float(np.quantile(points[:, 2], 0.98))
    keep = np.zeros(len(others), bool)
    for label in np.unique(labels):
        own = labels == label
        if np.quantile(others[own, 2], 0.98) < top + slack:
            keep |= own
    return keep


def _support_height(points: np.ndarray, others: np.ndarray, *, grow: float = 0.005) -> float:
    """Height of the objects an elevated object rests on, 0 when it stands on the table.

    An object whose lowest observed point is well above the table (by 1.5 cm and a quarter of
    its height) either stands behind something that hides its foot, or rests on other objects.
    In the second case those objects' surfaces show under its footprint (they stick out from
    below its edges), not in front of it: points of other objects inside its footprint's
    convex hull grown by ``grow``, below its lowest point, give the support height (their 75th
    percentile) when there are at least 10.
    """
    from scipy.spatial import ConvexHull, Delaunay, QhullError

    bottom = float(np.quantile(points[:, 2], 0.02))
    top = float(np.quantile(points[:, 2], 0.98))
    if bottom < max(0.015, 0.25 * top):
        return 0.0
    xy = points[:, :2]
    low, high = xy.min(axis=0) - grow, xy.max(axis=0) + grow
    candidates = others[
        (others[:, 2] > 0.005)
        & (others[:, 2] < bottom)
        & np.all((others[:, :2] >= low) & (others[:, :2] <= high), axis=1)
    ]
    if len(candidates) < 10:
        return 0.0
    try:
        corners = xy[ConvexHull(xy).vertices]
    except QhullError:
        return 0.0
    centre = corners.mean(axis=0)
    radial = corners - centre
    corners = corners + grow * radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    under = Delaunay(corners).find_simplex(candidates[:, :2]) >= 0
    return float(np.quantile(candidates[under, 2], 0.75)) if under.sum() >= 10 else 0.0


def _floor_under(observed: np.ndarray, others: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """``(nx, ny)`` heights of other objects' surfaces below the object's observed columns.

    A column's floor is the highest other-object point in it that is lower than the object's
    own lowest point there, where at least 3 such points agree (a stray edge pixel of a
    neighbour must not cut the object); other columns stay at the table (0).
    """
    idx, _ = grid.index(others)
    # Points above or below the grid still mark their column: only x and y must be inside.
    in_columns = (idx[:, 0] >= 0) & (idx[:, 0] < grid.shape[0]) & (idx[:, 1] >= 0) & (idx[:, 1] < grid.shape[1])
    idx, heights = idx[in_columns], others[in_columns, 2]
    _, _, zs = grid.axes()
    seen_columns = observed.any(axis=2)
    own_lowest = np.where(seen_columns, zs[np.argmax(observed, axis=2)], -np.inf)
    below = heights < own_lowest[idx[:, 0], idx[:, 1]] - grid.voxel
    floor = np.zeros(grid.shape[:2])
    count = np.zeros(grid.shape[:2], int)
    np.maximum.at(floor, (idx[below, 0], idx[below, 1]), heights[below])
    np.add.at(count, (idx[below, 0], idx[below, 1]), 1)
    footprint = seen_columns & (count >= 3)
    return np.where(footprint, np.clip(floor, 0.0, None), 0.0)
