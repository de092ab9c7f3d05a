"""A superquadric resting on the table, fitted robustly with a free-space penalty.

In the manner of EMS (Liu et al. 2022) the fit is a robust one to the radial distance of the
points to the surface, but two facts of a tabletop replace EMS's outlier model and multi-start:

- **support**: the superquadric stands on what is under it: it spans from a bottom height
  (the table, 0, or the surface of the object it is stacked on, and never above the lowest
  observed point) to the object's top. Either its own z axis is vertical
  (upright box, can, fruit) or horizontal (a lying can or bottle); both are tried.
- **free space**: surface samples of the superquadric that fall in space the camera saw empty
  are penalised by how deep they are in it, so the hidden side may grow only into the shadow.

Parameters (per orientation mode): centre ``(cx, cy)``, yaw, the two horizontal semi-axes and
the shape exponents ``e1`` (profile along the superquadric's z) and ``e2`` (its cross-section),
both kept in ``[0.1, 1]`` (convex shapes from box to ellipsoid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from scenecomplete.backends.classical.shapes.volume import Observation

MODES = ("upright", "lying", "lying_across")
"""Orientation modes: superquadric z vertical; horizontal along the footprint's major axis; along
the minor axis."""

_EPS_RANGE = (0.1, 1.0)


@dataclass(frozen=True)
class Superquadric:
    """A fitted superquadric in the support frame.

    Attributes:
        mode: one of :data:`MODES`.
        centre: ``(3,)`` frame coordinates, metres.
        yaw: rotation about the vertical, radians.
        semi_axes: ``(3,)`` along the superquadric's own x, y, z, metres.
        exponents: ``(e1, e2)``.
        cost: mean robust residual (metres) plus the free-space penalty, lower is better.
    """

    mode: str
    centre: np.ndarray
    yaw: float
    semi_axes: np.ndarray
    exponents: tuple[float, float]
    cost: float

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` frame points in the superquadric's own axes."""
        return _to_canonical(points, self.mode, self.centre, self.yaw)

    def inside_function(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` the inside-outside function F (< 1 inside)."""
        return _inside_outside(self.to_canonical(points), self.semi_axes, *self.exponents)


def _rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _to_canonical(points: np.ndarray, mode: str, centre: np.ndarray, yaw: float) -> np.ndarray:
    q = (points - centre) @ _rotation(yaw)  # (along yaw, across, up)
    if mode == "upright":
        return q
    # Lying: own z along the yaw direction, own x vertical.
    return q[:, [2, 1, 0]]


def _from_canonical(q: np.ndarray, mode: str, centre: np.ndarray, yaw: float) -> np.ndarray:
    if mode != "upright":
        q = q[:, [2, 1, 0]]
    return q @ _rotation(yaw).T + centre


def _inside_outside(q: np.ndarray, axes: np.ndarray, e1: float, e2: float) -> np.ndarray:
    a = np.abs(q) / axes + 1e-12
    xy = (a[:, 0] ** (2.0 / e2) + a[:, 1] ** (2.0 / e2)) ** (e2 / e1)
    return xy + a[:, 2] ** (2.0 / e1)


def _signed_power(base: np.ndarray, exponent: float) -> np.ndarray:
    return np.sign(base) * np.abs(base) ** exponent


def surface_samples(axes: np.ndarray, e1: float, e2: float, n_eta: int = 9, n_omega: int = 16) -> np.ndarray:
    """``(n_eta * n_omega, 3)`` points on the canonical superquadric surface."""
    eta, omega = np.meshgrid(
        np.linspace(-np.pi / 2, np.pi / 2, n_eta), np.linspace(-np.pi, np.pi, n_omega, endpoint=False), indexing="ij"
    )
    eta, omega = eta.ravel(), omega.ravel()
    ce, se = _signed_power(np.cos(eta), e1), _signed_power(np.sin(eta), e1)
    return np.stack(
        [axes[0] * ce * _signed_power(np.cos(omega), e2), axes[1] * ce * _signed_power(np.sin(omega), e2), axes[2] * se],
        axis=1,
    )


def fit_superquadric(
    observation: Observation,
    mode: str,
    *,
    free_weight: float = 3.0,
    max_points: int = 400,
    rng: np.random.Generator | None = None,
) -> Superquadric:
    """Fit one orientation mode (see :data:`MODES`)."""
    rng = rng or np.random.default_rng(0)
    points = observation.points
    if len(points) > max_points:
        points = points[rng.choice(len(points), max_points, replace=False)]
    top = max(observation.top, 2 * observation.grid.voxel)
    # The bottom rests on the table (0) unless the object is stacked on another; then it
    # starts on that one's surface and may settle anywhere down to it.
    resting = observation.floor[observation.observed.any(axis=2)]
    lowest = min(max(observation.bottom, 0.0), top - 2 * observation.grid.voxel)
    bottom0 = float(np.median(resting)) if len(resting) and np.mean(resting > 0) > 0.5 else 0.0
    bottom0 = min(bottom0, lowest)
    xy = points[:, :2]
    centre_xy = np.median(xy, axis=0)
    _, _, principal = np.linalg.svd(xy - centre_xy, full_matrices=False)
    major = principal[0]
    yaw0 = float(np.arctan2(major[1], major[0]))
    if mode == "lying_across":
        yaw0 += np.pi / 2
    q = (xy - centre_xy) @ _rotation(yaw0)[:2, :2]
    half = np.maximum(0.5 * np.ptp(q, axis=0), observation.grid.voxel)
    # The hidden back is behind the observed points: start the centre a little behind them.
    centre0 = centre_xy + np.array([0.25 * half.min(), 0.0])
    size = float(np.max(half)) * 2 + observation.grid.voxel

    def unpack(params: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float, float]:
        cx, cy, yaw, along, across, e1, e2, bottom = params
        vertical_half = (top - bottom) / 2.0
        centre = np.array([cx, cy, (top + bottom) / 2.0])
        if mode == "upright":
            axes = np.array([along, across, vertical_half])
        else:
            axes = np.array([vertical_half, across, along])
        return centre, yaw, axes, e1, e2

    n_surface = 9 * 16

    def residuals(params: np.ndarray) -> np.ndarray:
        centre, yaw, axes, e1, e2 = unpack(params)
        canonical = _to_canonical(points, mode, centre, yaw)
        f = _inside_outside(canonical, axes, e1, e2)
        radius = np.linalg.norm(canonical, axis=1)
        radial = radius * (1.0 - f ** (-e1 / 2.0))
        surface = _from_canonical(surface_samples(axes, e1, e2), mode, centre, yaw)
        penetration = observation.free_penetration(surface)
        return np.concatenate([radial, free_weight * penetration * np.sqrt(len(points) / n_surface)])

    start = np.array([centre0[0], centre0[1], yaw0, half[0], half[1], 0.5, 0.5, bottom0])
    lower = np.array(
        [centre_xy[0] - size, centre_xy[1] - size, yaw0 - np.pi, 0.003, 0.003, _EPS_RANGE[0], _EPS_RANGE[0], 0.0]
    )
    upper = np.array(
        [centre_xy[0] + size, centre_xy[1] + size, yaw0 + np.pi, size, size, _EPS_RANGE[1], _EPS_RANGE[1], lowest + 1e-6]
    )
    start = np.clip(start, lower, upper)
    fit = least_squares(
        residuals, start, bounds=(lower, upper), loss="huber", f_scale=observation.grid.voxel, max_nfev=60, x_scale="jac"
    )
    centre, yaw, axes, e1, e2 = unpack(fit.x)
    cost = float(np.mean(np.abs(fit.fun)))
    return Superquadric(mode=mode, centre=centre, yaw=float(yaw), semi_axes=axes, exponents=(float(e1), float(e2)), cost=cost)


def fit_best_superquadrics(observation: Observation) -> list[Superquadric]:
    """One fit per orientation mode, lowest cost first."""
    return sorted((fit_superquadric(observation, mode) for mode in MODES), key=lambda s: s.cost)


def superquadric_occupancy(observation: Observation, *, rank: int = 0) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: the ``rank``-th best superquadric (orientation mode)."""
    fits = fit_best_superquadrics(observation)
    chosen = fits[min(rank, len(fits) - 1)]
    centers = observation.grid.centers().reshape(-1, 3)
    return (chosen.inside_function(centers) <= 1.0).reshape(observation.grid.shape)
