"""Single-view visual hull with a thickness prior.

The object lies inside the ray cone of its amodal silhouette, not in seen-empty space, above
the table. One view leaves that cone open behind the object (its whole shadow), so a thickness
prior closes it: the object reaches at most ``thickness`` times its observed width behind its
front-most point (household objects are about as deep as they are wide).
"""

from __future__ import annotations

import numpy as np

from scenecomplete.backends.classical.shapes.volume import Observation


def visual_hull_occupancy(observation: Observation, *, thickness: float = 1.0) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: amodal cone ∩ not seen-empty ∩ within the depth prior."""
    points = observation.points
    front = np.quantile(points[:, 0], 0.02)
    width = np.quantile(points[:, 1], 0.98) - np.quantile(points[:, 1], 0.02)
    depth = np.quantile(points[:, 0], 0.98) - front
    reach = front + max(thickness * max(width, depth), 2 * observation.grid.voxel)
    x, _, zs = observation.grid.axes()
    within = (x <= reach)[:, None, None] & (zs <= observation.top + observation.grid.voxel)[None, None, :]
    return observation.in_amodal & ~observation.free & within
