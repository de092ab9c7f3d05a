"""A superquadric resting on what is under it, fitted robustly with a free-space penalty.

In the manner of EMS (Liu et al. 2022) the fit is a robust one to the radial distance of the
points to the surface, but the facts of a tabletop replace EMS's outlier model and multi-start:

- **support**: an object stands on its floor (the table, 0, or the objects it is stacked on,
  see ``Observation.floor``; never above its lowest observed point) and reaches its observed
  top, so an upright superquadric's vertical semi-axis and centre height are fixed by the
  observation and the hidden bottom needs no guess. Its own z axis is either vertical
  (``upright``: a standing box, can or fruit) or horizontal (``lying`` along the footprint's
  major axis, ``lying_across`` along the minor one: a can or bottle on its side).
- **tilt**: an object that leans on another is none of these. The ``tilted`` mode starts from
  the best of them and frees the centre height, the three semi-axes and two tilt angles (up to
  60 degrees); it is preferred only when it explains the points clearly better (the support
  prior is worth keeping otherwise).
- **free space**: surface samples that fall in space the camera saw empty are penalised by how
  deep they are in it, so the hidden side may grow only into the camera's shadow.
- **table**: surface samples below the table are penalised by how far below it they are
  (``_TABLE_WEIGHT`` times the free-space weight). Nothing else bounds the hidden thickness of a
  tilted fit: a box leaning at 16 degrees grew its unseen side down through the table (the
  camera's shadow), and the table cut then left a box three times too thick.

Shape exponents ``e1`` (profile along the superquadric's own z) and ``e2`` (its cross-section)
stay in ``[0.1, 1]``: convex shapes from box to ellipsoid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from scenecomplete.backends.classical.shapes.volume import Observation

MODES = ("upright", "lying", "lying_across")
"""Supported orientation modes: own z vertical; horizontal along the footprint's major axis;
horizontal along its minor axis. ``tilted`` is fitted from the best of these."""

_EPS_RANGE = (0.1, 1.0)
_MAX_TILT = np.radians(60.0)
_TILT_GAIN = 0.8
"""The tilted fit replaces the supported one when its cost is below this fraction of it."""
_N_ETA, _N_OMEGA = 8, 12
_TABLE_WEIGHT = 3.0
"""Penalty per metre of surface below the table, relative to the free-space one (the table is
certain; the free-space carve has a margin and sensor noise). Dev scenes, generation only: 1x
gave scene MIoU 0.672, 3x 0.675, 10x 0.675, none 0.661 (the fits are noisy at +-0.005: this
implementation of 3x measured 0.670)."""

# Columns: the superquadric's own x, y, z axes in (along yaw, across, up) coordinates.
_LYING_AXES = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Superquadric:
    """A fitted superquadric in the support frame.

    Attributes:
        mode: one of :data:`MODES` or ``"tilted"``.
        centre: ``(3,)`` frame coordinates, metres.
        rotation: ``(3, 3)`` columns are the superquadric's own axes in frame coordinates.
        semi_axes: ``(3,)`` along its own x, y, z, metres.
        exponents: ``(e1, e2)``.
        cost: mean absolute residual (metres, free-space penalty included), lower is better.
    """

    mode: str
    centre: np.ndarray
    rotation: np.ndarray
    semi_axes: np.ndarray
    exponents: tuple[float, float]
    cost: float

    def inside_function(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` the inside-outside function F of ``(N, 3)`` frame points (< 1 inside)."""
        return _inside_outside((points - self.centre) @ self.rotation, self.semi_axes, *self.exponents)


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _tilt(pitch: float, roll: float) -> np.ndarray:
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    about_y = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    about_x = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return about_y @ about_x


def _inside_outside(q: np.ndarray, axes: np.ndarray, e1: float, e2: float) -> np.ndarray:
    a = np.abs(q) / axes + 1e-12
    xy = (a[:, 0] ** (2.0 / e2) + a[:, 1] ** (2.0 / e2)) ** (e2 / e1)
    return xy + a[:, 2] ** (2.0 / e1)


def _signed_power(base: np.ndarray, exponent: float) -> np.ndarray:
    return np.sign(base) * np.abs(base) ** exponent


def _angle_grid(n_eta: int, n_omega: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    eta, omega = np.meshgrid(
        np.linspace(-np.pi / 2, np.pi / 2, n_eta), np.linspace(-np.pi, np.pi, n_omega, endpoint=False), indexing="ij"
    )
    return np.cos(eta).ravel(), np.sin(eta).ravel(), np.cos(omega).ravel(), np.sin(omega).ravel()


_ANGLES = _angle_grid(_N_ETA, _N_OMEGA)
"""Cosines and sines of the sampling angles: the fit evaluates the surface ~1000 times."""


def surface_samples(axes: np.ndarray, e1: float, e2: float) -> np.ndarray:
    """``(_N_ETA * _N_OMEGA, 3)`` points on the canonical superquadric surface."""
    cos_eta, sin_eta, cos_omega, sin_omega = _ANGLES
    ce, se = _signed_power(cos_eta, e1), _signed_power(sin_eta, e1)
    return np.stack(
        [axes[0] * ce * _signed_power(cos_omega, e2), axes[1] * ce * _signed_power(sin_omega, e2), axes[2] * se],
        axis=1,
    )


def _sample(observation: Observation, max_points: int) -> np.ndarray:
    points = observation.points
    if len(points) > max_points:
        points = points[np.random.default_rng(0).choice(len(points), max_points, replace=False)]
    return points


def _residual_function(observation: Observation, points: np.ndarray, free_weight: float, unpack):
    weight = free_weight * np.sqrt(len(points) / (_N_ETA * _N_OMEGA))

    def residuals(params: np.ndarray) -> np.ndarray:
        centre, rotation, axes, e1, e2 = unpack(params)
        canonical = (points - centre) @ rotation
        f = _inside_outside(canonical, axes, e1, e2)
        radial = np.sqrt(np.einsum("ij,ij->i", canonical, canonical)) * (1.0 - f ** (-e1 / 2.0))
        surface = surface_samples(axes, e1, e2) @ rotation.T + centre
        penalties = [radial, weight * observation.free_penetration(surface)]
        if observation.frame.has_table:
            penalties.append(_TABLE_WEIGHT * weight * np.maximum(0.0, -surface[:, 2]))
        return np.concatenate(penalties)

    return residuals


def fit_superquadric(
    observation: Observation, mode: str, *, free_weight: float = 3.0, max_points: int = 300
) -> Superquadric:
    """Fit one supported orientation mode (see :data:`MODES`)."""
    points = _sample(observation, max_points)
    voxel = observation.grid.voxel
    top = max(observation.top, 2 * voxel)
    resting = observation.floor[observation.observed.any(axis=2)]
    lowest = min(max(observation.bottom, 0.0), top - 2 * voxel)
    bottom = min(float(np.median(resting)) if len(resting) else 0.0, lowest)
    vertical_half = (top - bottom) / 2.0
    xy = points[:, :2]
    centre_xy = np.median(xy, axis=0)
    _, _, principal = np.linalg.svd(xy - centre_xy, full_matrices=False)
    yaw0 = float(np.arctan2(principal[0][1], principal[0][0])) + (np.pi / 2 if mode == "lying_across" else 0.0)
    local = (xy - centre_xy) @ _yaw(yaw0)[:2, :2]
    half = np.maximum(0.5 * np.ptp(local, axis=0), voxel)
    # The hidden back is behind the observed points: start the centre a little behind them.
    centre0 = centre_xy + np.array([0.25 * half.min(), 0.0])
    size = float(np.max(half)) * 2 + voxel
    own_axes = np.eye(3) if mode == "upright" else _LYING_AXES

    def unpack(params: np.ndarray):
        cx, cy, yaw, along, across, e1, e2 = params
        centre = np.array([cx, cy, (top + bottom) / 2.0])
        axes = (
            np.array([along, across, vertical_half]) if mode == "upright" else np.array([vertical_half, across, along])
        )
        return centre, _yaw(yaw) @ own_axes, axes, e1, e2

    start = np.array([centre0[0], centre0[1], yaw0, half[0], half[1], 0.5, 0.5])
    lower = np.array(
        [centre_xy[0] - size, centre_xy[1] - size, yaw0 - np.pi, 0.003, 0.003, _EPS_RANGE[0], _EPS_RANGE[0]]
    )
    upper = np.array([centre_xy[0] + size, centre_xy[1] + size, yaw0 + np.pi, size, size, _EPS_RANGE[1], _EPS_RANGE[1]])
    # A tiny object's observed half-extents can be below the smallest semi-axis allowed.
    start = np.clip(start, lower + 1e-9, upper - 1e-9)
    residuals = _residual_function(observation, points, free_weight, unpack)
    fit = least_squares(
        residuals, start, bounds=(lower, upper), loss="huber", f_scale=voxel, max_nfev=40, x_scale="jac"
    )
    centre, rotation, axes, e1, e2 = unpack(fit.x)
    return Superquadric(mode, centre, rotation, axes, (float(e1), float(e2)), float(np.mean(np.abs(fit.fun))))


def fit_tilted(
    observation: Observation, start: Superquadric, *, free_weight: float = 3.0, max_points: int = 300
) -> Superquadric:
    """Refine ``start`` with free centre height, semi-axes and tilt (no support prior)."""
    points = _sample(observation, max_points)
    voxel = observation.grid.voxel
    base = start.rotation

    def unpack(params: np.ndarray):
        cx, cy, cz, yaw, pitch, roll, a1, a2, a3, e1, e2 = params
        rotation = _yaw(yaw) @ _tilt(pitch, roll) @ base
        return np.array([cx, cy, cz]), rotation, np.array([a1, a2, a3]), e1, e2

    size = float(np.max(np.ptp(points, axis=0))) + voxel
    # Exponents restart from the middle: the supported fit may have rounded a tilted box.
    x0 = np.array([*start.centre, 0.0, 0.0, 0.0, *start.semi_axes, 0.5, 0.5])
    lower = np.array(
        [*(start.centre - size), -np.pi, -_MAX_TILT, -_MAX_TILT, 0.003, 0.003, 0.003, *[_EPS_RANGE[0]] * 2]
    )
    upper = np.array([*(start.centre + size), np.pi, _MAX_TILT, _MAX_TILT, size, size, size, *[_EPS_RANGE[1]] * 2])
    x0 = np.clip(x0, lower + 1e-9, upper - 1e-9)
    residuals = _residual_function(observation, points, free_weight, unpack)
    fit = least_squares(residuals, x0, bounds=(lower, upper), loss="huber", f_scale=voxel, max_nfev=60, x_scale="jac")
    centre, rotation, axes, e1, e2 = unpack(fit.x)
    return Superquadric("tilted", centre, rotation, axes, (float(e1), float(e2)), float(np.mean(np.abs(fit.fun))))


def fit_best_superquadrics(observation: Observation) -> list[Superquadric]:
    """Every mode's fit, best first; the tilted one leads only if clearly better.

    Kept in the observation's memo: the seeds of one object share it.
    """
    cached = observation.memo.get("superquadrics")
    if cached is not None:
        return list(cached)
    supported = sorted((fit_superquadric(observation, mode) for mode in MODES), key=lambda s: s.cost)
    tilted = fit_tilted(observation, supported[0])
    fits = [tilted, *supported] if tilted.cost < _TILT_GAIN * supported[0].cost else [*supported, tilted]
    observation.memo["superquadrics"] = tuple(fits)
    return fits


def superquadric_occupancy(observation: Observation, *, rank: int = 0) -> np.ndarray:
    """``(nx, ny, nz)`` bool proposal: the ``rank``-th best superquadric."""
    fits = fit_best_superquadrics(observation)
    chosen = fits[min(rank, len(fits) - 1)]
    centers = observation.grid.centers().reshape(-1, 3)
    return (chosen.inside_function(centers) <= 1.0).reshape(observation.grid.shape)
