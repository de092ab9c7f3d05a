"""Planes ``n . x + d = 0`` (unit ``n``, metres): least squares, RANSAC, orientation.

A plane is a ``(4,)`` float64 array ``(nx, ny, nz, d)`` with ``|n| = 1``; the signed distance of
a point ``x`` is ``n . x + d``, positive on the side ``n`` points to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _check_points(points: np.ndarray, minimum: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got shape {points.shape}")
    if len(points) < minimum:
        raise ValueError(f"need at least {minimum} points to fit a plane, got {len(points)}")
    if not np.isfinite(points).all():
        raise ValueError("points contain NaN or infinite coordinates")
    return points


def signed_distance(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """``(N,)`` signed distances, metres, of ``(N, 3)`` points to a plane."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    # einsum, not a BLAS mat-vec: with an inner size of 3, BLAS threads only cost time.
    return np.einsum("ni,i->n", points, np.asarray(plane[:3], np.float64)) + plane[3]


def orient_plane(plane: np.ndarray, viewpoint: np.ndarray | None = None) -> np.ndarray:
    """The same plane with its normal pointing to ``viewpoint`` (default: the origin).

    For a table seen by a camera at the origin this is the "up" normal: the camera side.
    """
    plane = np.asarray(plane, dtype=np.float64)
    viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)
    return -plane if signed_distance(viewpoint, plane)[0] < 0 else plane.copy()


def fit_plane_lstsq(points: np.ndarray) -> np.ndarray:
    """Total least squares plane through ``(N, 3)`` points (N >= 3): the centroid and the
    direction of least variance. The normal's sign is arbitrary; see :func:`orient_plane`."""
    points = _check_points(points, 3)
    centroid = points.mean(axis=0)
    # The right singular vector of the smallest singular value is the normal (orthogonal
    # regression, so the error is measured perpendicular to the plane, not along z).
    _, singular, vt = np.linalg.svd(points - centroid, full_matrices=False)
    if singular[1] < 1e-12 * max(1.0, singular[0]):
        raise ValueError("points are collinear: the plane is undefined")
    normal = vt[2] / np.linalg.norm(vt[2])
    return np.concatenate([normal, [-normal @ centroid]])


@dataclass(frozen=True, eq=False)
class PlaneFit:
    """A RANSAC result.

    Attributes:
        plane: ``(4,)`` refined plane, normal towards the viewpoint.
        inliers: ``(N,)`` bool, points within the threshold of ``plane``.
        rmse: RMS distance of the inliers to ``plane``, metres.
    """

    plane: np.ndarray
    inliers: np.ndarray
    rmse: float

    @property
    def inlier_count(self) -> int:
        return int(self.inliers.sum())


def fit_plane_ransac(
    points: np.ndarray,
    rng: np.random.Generator,
    *,
    threshold: float = 0.006,
    iterations: int = 256,
    sample_size: int = 4000,
    below_penalty: float = 0.0,
    below_margin: float = 0.02,
    viewpoint: np.ndarray | None = None,
    refine_steps: int = 3,
    refine_sample: int = 30_000,
) -> PlaneFit:
    """The dominant plane of ``(N, 3)`` points by RANSAC, refined by least squares on inliers.

    Hypotheses are scored on a random subsample of ``sample_size`` points (all hypotheses at
    once, as one ``(iterations, sample_size)`` distance matrix), so the cost does not grow with
    the image size. The best hypothesis is then refined ``refine_steps`` times by least squares
    on its inliers (among ``refine_sample`` points), and the inliers of all points computed.

    Args:
        points: ``(N, 3)`` metres, N >= 3.
        rng: the random generator (the caller owns the seed).
        threshold: inlier distance, metres.
        iterations: number of 3-point hypotheses.
        sample_size: points used to score hypotheses.
        below_penalty: score = inliers - ``below_penalty`` x points more than ``below_margin``
            behind the plane (on the side away from ``viewpoint``). A table has almost nothing
            behind it, while the top of a large box has the whole table behind it, so a
            positive penalty prefers the support surface over an object's face.
        below_margin: metres behind the plane before a point counts against it.
        viewpoint: ``(3,)`` where the normal points to (default: the camera origin).
        refine_steps: least-squares refinements.
        refine_sample: points (a random subsample) the refinements use.

    Returns:
        The :class:`PlaneFit`; the caller decides whether its inlier count makes it a table.
    """
    points = _check_points(points, 3)
    if threshold <= 0:
        raise ValueError(f"threshold must be positive, got {threshold}")
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {iterations}")
    viewpoint = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)

    sample = points[rng.choice(len(points), size=min(sample_size, len(points)), replace=False)]
    triplets = sample[rng.integers(0, len(sample), size=(iterations, 3))]
    normals = np.cross(triplets[:, 1] - triplets[:, 0], triplets[:, 2] - triplets[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    usable = lengths > 1e-9  # degenerate (collinear or repeated) triplets carry no plane
    if not usable.any():
        raise ValueError("no three non-collinear points found: the plane is undefined")
    normals = normals[usable] / lengths[usable, None]
    offsets = -np.einsum("ij,ij->i", normals, triplets[usable, 0])
    # Orient every hypothesis towards the viewpoint so "behind" means the same for all.
    flip = normals @ viewpoint + offsets < 0
    normals[flip] *= -1
    offsets[flip] *= -1
    distances = sample @ normals.T + offsets  # (S, K)
    score = (np.abs(distances) < threshold).sum(axis=0).astype(np.float64)
    if below_penalty > 0:
        score -= below_penalty * (distances < -below_margin).sum(axis=0)
    best = int(np.argmax(score))
    plane = np.concatenate([normals[best], [offsets[best]]])
    plane = _refine(points, plane, rng, threshold, viewpoint, refine_steps, refine_sample)
    inliers = np.abs(signed_distance(points, plane)) < threshold
    residual = signed_distance(points[inliers], plane)
    rmse = float(np.sqrt(np.mean(residual**2))) if residual.size else float("inf")
    return PlaneFit(plane=plane, inliers=inliers, rmse=rmse)


def _refine(
    points: np.ndarray,
    plane: np.ndarray,
    rng: np.random.Generator,
    threshold: float,
    viewpoint: np.ndarray,
    steps: int,
    sample: int,
) -> np.ndarray:
    """``plane`` refined ``steps`` times by least squares on its inliers among ``sample`` of the
    points: least squares converges long before all of a frame's points."""
    refine_points = points
    if len(points) > sample:
        refine_points = points[rng.choice(len(points), size=sample, replace=False)]
    for _ in range(steps):
        close = np.abs(signed_distance(refine_points, plane)) < threshold
        if close.sum() < 3:
            break
        try:
            plane = orient_plane(fit_plane_lstsq(refine_points[close]), viewpoint)
        except ValueError:
            break
    return plane


def plane_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between the normals of two planes, degrees (sign of the normals respected)."""
    na = np.asarray(a, dtype=np.float64)[:3]
    nb = np.asarray(b, dtype=np.float64)[:3]
    cosine = na @ nb / (np.linalg.norm(na) * np.linalg.norm(nb))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def plane_basis(normal: np.ndarray) -> np.ndarray:
    """``(3, 2)`` orthonormal in-plane axes of a plane with unit ``(3,)`` ``normal``.

    The first axis is ``normal x e`` for the camera axis ``e`` least aligned with the normal
    (x, or y when the normal is nearly x), the second ``normal x first``: deterministic, so
    rasters in plane coordinates are reproducible.
    """
    normal = np.asarray(normal, dtype=np.float64)
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    first = np.cross(normal, helper)
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(normal, first)], axis=1)
