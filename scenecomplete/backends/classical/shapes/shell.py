"""Thin-walled objects: a shell behind the observed surface, for vessels seen from above.

A bowl, a mug or a cup is mostly air: a single view sees into its cavity, and filling that
shape solid (as every other family does below the observed inner surface) overestimates its
volume several times. The cavity is recognisable in the cloud: seen from above, part of the
object's surface lies well below a rim that surrounds it on (nearly) every side, which a solid
convex object never shows.

The shell family keeps the voxels within a wall thickness of the observed points and of
their mirror image about the best symmetry plane (which stands in for the hidden outer wall),
minus what the camera saw empty.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.shapes.symmetry import symmetric_points
from scenecomplete.backends.classical.shapes.volume import Observation


def cavity_fraction(observation: Observation, *, min_depth: float = 0.015, reach: float = 0.6) -> float:
    """Fraction of the object's observed columns that look into a vessel.

    On the height map of the observed points (highest point per grid column), a column is a
    cavity column when, in at least 7 of 8 compass directions within ``reach`` times the
    object's size, some column is higher than it by ``max(min_depth, 20% of the top height)``:
    it is surrounded by a rim. A bottle's shoulder has the neck on one side only, a box or a
    ball has nothing higher around its interior.
    """
    grid = observation.grid
    idx, inside = grid.index(observation.points)
    idx, heights = idx[inside], observation.points[inside, 2]
    height_map = np.full(grid.shape[:2], -np.inf)
    np.maximum.at(height_map, (idx[:, 0], idx[:, 1]), heights)
    seen = np.isfinite(height_map)
    if seen.sum() < 10:
        return 0.0
    size = float(np.max(np.ptp(observation.points[:, :2], axis=0)))
    steps = max(1, int(reach * size / grid.voxel))
    threshold = max(min_depth, 0.2 * observation.top)
    surrounded = np.zeros(grid.shape[:2], int)
    padded = np.pad(height_map, steps, constant_values=-np.inf)
    nx, ny = grid.shape[:2]
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        highest = np.full(grid.shape[:2], -np.inf)
        for step in range(1, steps + 1):
            ox, oy = steps + dx * step, steps + dy * step
            highest = np.maximum(highest, padded[ox : ox + nx, oy : oy + ny])
        surrounded += highest > height_map + threshold
    return float(np.mean(surrounded[seen] >= 7))


def shell_occupancy(observation: Observation, *, thickness: float = 0.005) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: voxels within ``thickness`` of the (mirror-completed) points."""
    grid = observation.grid
    completed = symmetric_points(observation, second_plane=False)
    surface = np.zeros(grid.shape, bool)
    idx, inside = grid.index(completed)
    surface[tuple(idx[inside].T)] = True
    distance = ndimage.distance_transform_edt(~surface) * grid.voxel
    return distance <= max(thickness, 0.75 * grid.voxel)
