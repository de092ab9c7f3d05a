"""Thin-walled objects: a shell behind the observed surface, for vessels, plates and lids.

A bowl, a mug or a cup is mostly air: a single view sees into its cavity, and filling that
shape solid (as every other family does below the observed inner surface) overestimates its
volume several times. The cavity is recognisable in the cloud: seen from above, part of the
object's surface lies well below a rim that surrounds it on (nearly) every side, which a solid
convex object never shows. A vessel tilted towards the camera defeats that height-map test (its
low side is no rim), but not the view's own version of it (:func:`seen_into_fraction`): the
inside lies behind the plane of the silhouette's edge, where a convex solid bulges in front.

Two more thin-walled shapes are recognisable by their proportions: a plate (wide and very
flat) and a lid (a wide dome whose rim rests on the table: its silhouette's edge is low, where
a box's or a bowl's is at its top). Solid, each is many times its true volume. A third is
recognisable in the image: a ring, frame or open lid whose silhouette encloses a large hole
through which the camera sees what lies behind it (:func:`see_through_fraction`); filled, it
is a disc where there is a rim — whatever the object's tilt, which defeats the other tests.

The shell family keeps the voxels within a wall thickness of the observed points and of
their mirror image about the best symmetry plane (which stands in for the hidden outer wall),
minus what the camera saw empty.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from scenecomplete.backends.classical.shapes.symmetry import symmetric_points
from scenecomplete.backends.classical.shapes.volume import Observation
from scenecomplete.geometry.camera import backproject
from scenecomplete.model import CameraIntrinsics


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


def rim_height_ratio(observation: Observation) -> float:
    """Median height of the footprint's outline cells over the top height (1 for a box or a
    bowl seen from above, about 0.5 for a ball, small for a dome resting on its rim)."""
    grid = observation.grid
    idx, inside = grid.index(observation.points)
    idx, heights = idx[inside], observation.points[inside, 2]
    height_map = np.zeros(grid.shape[:2])
    np.maximum.at(height_map, (idx[:, 0], idx[:, 1]), heights)
    seen = ndimage.binary_closing(height_map > 0, np.ones((3, 3), bool), iterations=2) & (height_map > 0)
    outline = seen & ~ndimage.binary_erosion(seen, np.ones((3, 3), bool), iterations=2)
    if outline.sum() < 5:
        return 1.0
    return float(np.median(height_map[outline]) / max(observation.top, 1e-6))


def see_through_fraction(
    depth: np.ndarray, mask: np.ndarray, *, behind: float = 0.01, min_hole_pixels: int = 50
) -> float:
    """Fraction of a silhouette's filled area that is a hole the camera sees through.

    The holes of the ``(H, W)`` bool visible ``mask`` are the pixels its filled outline adds; a
    hole pixel is seen through when its ``(H, W)`` depth (metres, 0 or non-finite: nothing
    seen) is more than ``behind`` metres beyond the plane fitted to the object's own depth in
    the image (an object lying on top of a box fills a hole in the box's mask from the front,
    and says nothing about the box being a ring). Holes under ``min_hole_pixels`` in all count
    as none (a gap between a handle and a body, a speck of the table between two fingers).
    """
    mask = np.asarray(mask, dtype=bool)
    filled = ndimage.binary_fill_holes(mask)
    hole = filled & ~mask
    if hole.sum() < min_hole_pixels:
        return 0.0
    depth = np.asarray(depth, dtype=np.float64)
    rows, cols = np.nonzero(mask)
    own = depth[rows, cols]
    valid = np.isfinite(own) & (own > 0)
    if valid.sum() < 10:
        return 0.0
    design = np.column_stack([cols[valid], rows[valid], np.ones(valid.sum())])
    plane, *_ = np.linalg.lstsq(design, own[valid], rcond=None)
    rows, cols = np.nonzero(hole)
    seen = depth[rows, cols]
    expected = np.column_stack([cols, rows, np.ones(len(rows))]) @ plane
    through = ~(np.isfinite(seen) & (seen > 0)) | (seen > expected + behind)
    return float(through.sum() / filled.sum())


def seen_into_fraction(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    mask: np.ndarray,
    *,
    min_depth: float = 0.01,
    relative_depth: float = 0.1,
) -> float:
    """Fraction of a silhouette's interior that lies well behind the plane of its edge.

    The camera sees into a vessel whatever its tilt: the inside of a bowl leaning towards the
    camera lies behind the rim that outlines it. A solid convex object shows the opposite, its
    visible surface bulges towards the camera from the limb that outlines it, and a flat face
    lies in the plane of its edges. The edge is the mask's outer two pixels, lifted to 3D with
    the ``(H, W)`` depth (metres, 0 or non-finite: nothing seen) and fitted by a plane (total
    least squares); the interior is the mask eroded by three pixels. An interior point counts
    when it lies more than ``max(min_depth, relative_depth * edge size)`` behind that plane.
    """
    mask = np.asarray(mask, dtype=bool)
    cross = np.ones((3, 3), bool)
    edge = mask & ~ndimage.binary_erosion(mask, cross, iterations=2)
    interior = ndimage.binary_erosion(mask, cross, iterations=3)
    rim, inside = backproject(depth, intrinsics, edge), backproject(depth, intrinsics, interior)
    if len(rim) < 20 or len(inside) < 20:
        return 0.0
    centre = np.median(rim, axis=0)
    normal = np.linalg.svd(rim - centre, full_matrices=False)[2][2]
    if normal @ centre > 0:  # towards the camera, which sits at the origin
        normal = -normal
    size = float(np.linalg.norm(np.ptp(rim, axis=0)))
    behind = (inside - centre) @ normal < -max(min_depth, relative_depth * size)
    return float(behind.mean())


def is_thin_walled(
    observation: Observation,
    *,
    cavity: float = 0.09,
    wide: float = 0.15,
    flat: float = 0.2,
    dome_width: float = 0.12,
    dome_rim: float = 0.35,
    see_through: float = 0.3,
    seen_into: float = 0.3,
) -> bool:
    """Whether the object looks like a vessel (cavity fraction above ``cavity``), a plate
    (wider than ``wide`` metres, top below ``flat`` times its width), a lid (wider than
    ``dome_width``, rim height ratio below ``dome_rim``), a ring (the camera sees through
    more than ``see_through`` of its filled silhouette) or a vessel seen into at any tilt (more
    than ``seen_into`` of its visible interior behind its edge's plane). Remembered in the
    observation's memo."""
    key = ("thin_walled", cavity, wide, flat, dome_width, dome_rim, see_through, seen_into)
    known = observation.memo.get(key)
    if known is None:
        verdict = _looks_thin_walled(observation, cavity, wide, flat, dome_width, dome_rim, see_through, seen_into)
        known = observation.memo.setdefault(key, verdict)
    return known


def _looks_thin_walled(
    observation: Observation,
    cavity: float,
    wide: float,
    flat: float,
    dome_width: float,
    dome_rim: float,
    see_through: float,
    seen_into: float,
) -> bool:
    if observation.see_through > see_through or observation.seen_into > seen_into:
        return True
    width = float(np.max(np.ptp(observation.points[:, :2], axis=0)))
    if width >= wide and observation.top <= flat * width:
        return True
    if width >= dome_width and rim_height_ratio(observation) < dome_rim:
        return True
    return cavity_fraction(observation) > cavity


def shell_occupancy(observation: Observation, *, thickness: float = 0.005) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: voxels within ``thickness`` of the (mirror-completed) points."""
    grid = observation.grid
    completed = symmetric_points(observation, second_plane=False)
    surface = np.zeros(grid.shape, bool)
    idx, inside = grid.index(completed)
    surface[tuple(idx[inside].T)] = True
    distance = ndimage.distance_transform_edt(~surface) * grid.voxel
    return distance <= max(thickness, 0.75 * grid.voxel)
