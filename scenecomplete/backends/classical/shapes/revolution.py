"""Solid of revolution about a vertical axis: cans, bottles, cups, bowls, fruit, balls.

A vertical axis ``(ax, ay)`` and a radius per height layer are fitted jointly to the observed
points (each point should lie at its layer's radius from the axis; Huber loss against stray
points). One view sees barely half of each cross-section, but every visible arc pins the
same axis, so the hidden back is completed by the fitted circles. Layers without points take
the radius of the nearest populated layer above (the support rule), and the top ends at the
highest points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from scenecomplete.backends.classical.shapes.volume import Observation

_BAND_VOXELS = 3
"""Layers this many voxels thick share a radius: enough points per band, still a fine profile."""


@dataclass(frozen=True)
class RevolutionFit:
    """Axis ``(2,)`` in the support frame's ``(x, y)``, per-layer radii ``(nz,)`` (0 above the
    top), and the RMS radial residual of the points, metres."""

    axis: np.ndarray
    radii: np.ndarray
    rms: float


def _kasa_circle(xy: np.ndarray) -> tuple[np.ndarray, float]:
    # Algebraic circle fit: x^2 + y^2 = 2 a.x + c, solved linearly.
    design = np.column_stack([2 * xy, np.ones(len(xy))])
    rhs = (xy**2).sum(axis=1)
    solution, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    centre = solution[:2]
    return centre, float(np.sqrt(max(solution[2] + centre @ centre, 1e-8)))


def fit_revolution(observation: Observation, *, radius_scale: float = 1.0, max_points: int = 800) -> RevolutionFit:
    """Fit the axis and radius profile; ``radius_scale`` scales every radius (seed variation)."""
    grid = observation.grid
    points = observation.points
    if len(points) > max_points:
        points = points[np.random.default_rng(0).choice(len(points), max_points, replace=False)]
    _, _, zs = grid.axes()
    band = _BAND_VOXELS
    layer = np.clip(np.floor((points[:, 2] - zs[0]) / (grid.voxel * band) + 0.5).astype(int), 0, None)
    used, layer_index = np.unique(layer, return_inverse=True)
    xy = points[:, :2]
    centre0, _ = _kasa_circle(xy)
    radius0 = np.array([np.median(np.linalg.norm(xy[layer_index == j] - centre0, axis=1)) for j in range(len(used))])

    def residuals(params: np.ndarray) -> np.ndarray:
        axis, radii = params[:2], params[2:]
        return np.linalg.norm(xy - axis, axis=1) - radii[layer_index]

    start = np.concatenate([centre0, radius0])
    size = float(np.ptp(xy, axis=0).max()) + grid.voxel
    lower = np.concatenate([centre0 - 2 * size, np.full(len(used), 0.5 * grid.voxel)])
    upper = np.concatenate([centre0 + 2 * size, np.full(len(used), 0.75 * size + grid.voxel)])
    start = np.clip(start, lower + 1e-9, upper - 1e-9)
    fit = least_squares(residuals, start, bounds=(lower, upper), loss="huber", f_scale=grid.voxel, max_nfev=200)
    axis, band_radii = fit.x[:2], fit.x[2:] * radius_scale
    rms = float(np.sqrt(np.mean(fit.fun**2)))

    # Spread band radii to grid layers; fill gaps from the nearest band above, stop at the top.
    radii = np.zeros(len(zs))
    band_of_layer = np.floor((zs - zs[0]) / (grid.voxel * band) + 0.5).astype(int)
    radius_by_band = dict(zip(used.tolist(), band_radii.tolist(), strict=True))
    top = points[:, 2].max()
    current = 0.0
    for k in range(len(zs) - 1, -1, -1):
        if zs[k] > top + 0.5 * grid.voxel:
            continue
        current = radius_by_band.get(int(band_of_layer[k]), current)
        if current == 0.0:  # above the highest band with points: take the highest band
            current = band_radii[np.argmax(used)]
        radii[k] = current
    return RevolutionFit(axis=axis, radii=radii, rms=rms)


def revolution_occupancy(observation: Observation, *, radius_scale: float = 1.0) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: the fitted solid of revolution."""
    fit = fit_revolution(observation, radius_scale=radius_scale)
    x, y, _ = observation.grid.axes()
    distance = np.hypot(x[:, None] - fit.axis[0], y[None, :] - fit.axis[1])
    return distance[:, :, None] <= fit.radii[None, None, :]
