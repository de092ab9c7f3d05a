"""Planar-symmetry completion ("Mind the gap", Bohg et al. 2011).

Most household objects are mirror-symmetric about a vertical plane. The partial cloud is
mirrored about candidate vertical planes; a plane is scored by how many mirrored points land in
space the camera saw empty (impossible: the camera would have seen them) against how many land
on the observed surface (a symmetric object maps its visible halves onto each other). The best
plane's mirror image is added to the cloud, then a second plane roughly perpendicular to it is
tried the same way (a box or can is symmetric twice), and the union is surfaced by stacked
slice hulls and carved by free space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from scenecomplete.backends.classical.shapes.slices import stacked_hulls
from scenecomplete.backends.classical.shapes.volume import Observation


@dataclass(frozen=True)
class MirrorPlane:
    """A vertical plane ``normal . (x, y) = offset`` in the support frame, with its score.

    ``violation``: fraction of mirrored points inside seen-empty space; ``agreement``: fraction
    within a few millimetres of an observed point; ``score`` = agreement - 3 * violation.
    """

    normal: np.ndarray
    offset: float
    violation: float
    agreement: float

    @property
    def score(self) -> float:
        return self.agreement - 3.0 * self.violation


def mirror(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """Reflect ``(N, 3)`` frame points about the vertical plane ``normal . (x, y) = offset``."""
    n = np.array([normal[0], normal[1], 0.0])
    distance = points @ n - offset
    return points - 2.0 * distance[:, None] * n


def score_planes(
    observation: Observation,
    *,
    angles: int = 8,
    offsets: int = 11,
    agreement_radius: float = 0.004,
    sample: int = 300,
    rng: np.random.Generator | None = None,
) -> list[MirrorPlane]:
    """Every candidate vertical plane through the object, best first.

    Normals are ``angles`` directions over 180 degrees (plus the footprint's principal axes);
    offsets span the footprint's extent along each normal.
    """
    rng = rng or np.random.default_rng(0)
    points = observation.points
    if len(points) > sample:
        points = points[rng.choice(len(points), sample, replace=False)]
    tree = cKDTree(observation.points)
    xy = points[:, :2]
    centre = np.median(xy, axis=0)
    _, _, axes = np.linalg.svd(xy - centre, full_matrices=False)
    directions = [np.array([np.cos(t), np.sin(t)]) for t in np.linspace(0, np.pi, angles, endpoint=False)]
    directions += [axes[0], axes[1]]
    planes = []
    voxel = observation.grid.voxel
    for normal in directions:
        along = xy @ normal
        lo, hi = np.quantile(along, [0.02, 0.98])
        for offset in np.linspace(lo, hi, offsets):
            mirrored = mirror(points, normal, offset)
            violation = float(np.mean(observation.free_penetration(mirrored) > voxel))
            distances, _ = tree.query(mirrored, distance_upper_bound=agreement_radius)
            agreement = float(np.mean(np.isfinite(distances)))
            planes.append(MirrorPlane(normal=normal, offset=float(offset), violation=violation, agreement=agreement))
    return sorted(planes, key=lambda p: -p.score)


def symmetric_points(observation: Observation, *, rank: int = 0, second_plane: bool = True) -> np.ndarray:
    """``(M, 3)`` observed points plus their mirror images about the ``rank``-th best plane.

    With ``second_plane``, the completed cloud is mirrored again about the best plane whose
    normal is within 30 degrees of perpendicular to the first, if that adds no violation.
    """
    planes = observation.memo.get("mirror_planes")
    if planes is None:
        planes = observation.memo.setdefault("mirror_planes", score_planes(observation))
    first = planes[min(rank, len(planes) - 1)]
    completed = np.concatenate([observation.points, mirror(observation.points, first.normal, first.offset)])
    if second_plane:
        for plane in planes:
            if abs(plane.normal @ first.normal) < 0.5 and plane.violation <= first.violation + 0.02:
                again = mirror(completed, plane.normal, plane.offset)
                if np.mean(observation.free_penetration(again) > observation.grid.voxel) <= 0.05:
                    completed = np.concatenate([completed, again])
                break
    return completed


def symmetry_occupancy(observation: Observation, *, rank: int = 0, second_plane: bool = True) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: stacked hulls of the symmetric completion."""
    completed = symmetric_points(observation, rank=rank, second_plane=second_plane)
    grid = observation.grid
    return stacked_hulls(completed, grid, window=1.5 * grid.voxel, cumulative=True)
