"""Footprint extrusion carved by free space.

The object's footprint on the table is the convex hull of its points' drop onto the table,
optionally pushed back (away from the camera) to cover a hidden back the points do not reach;
it is extruded from the table to the object's top, and the finishing step carves away what the
camera saw empty. Without carving this is the HullExtrude reference; carving takes away the
parts of the prism the camera looked through (above a bottle's shoulders, in front of a
sphere's lower half), and a per-layer hull ("stacked") follows shapes that narrow upwards.
"""

from __future__ import annotations

import numpy as np

from scenecomplete.backends.classical.shapes.slices import hull_footprint, stacked_hulls
from scenecomplete.backends.classical.shapes.volume import Observation


def extrusion_occupancy(observation: Observation, *, back_extension: float = 0.0, stacked: bool = True) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal.

    Args:
        observation: the object's observation.
        back_extension: push the footprint back (+x) by this fraction of its observed depth.
        stacked: each layer's footprint is the hull of the points at or above it (follows a
            bottle's neck); otherwise one footprint for the whole height (a prism).
    """
    points = observation.points
    if back_extension > 0:
        depth = np.ptp(points[:, 0])
        shifted = points + np.array([back_extension * depth, 0.0, 0.0])
        points = np.concatenate([points, shifted])
    grid = observation.grid
    if stacked:
        return stacked_hulls(points, grid, window=1.5 * grid.voxel, cumulative=True)
    footprint = hull_footprint(points[:, :2], grid)
    _, _, zs = grid.axes()
    return footprint[:, :, None] & (zs <= observation.top + 0.5 * grid.voxel)[None, None, :]
