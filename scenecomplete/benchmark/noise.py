"""A RealSense-D435-like depth noise model for rendered, colour-aligned depth images.

:func:`apply_depth_noise` turns an exact depth image into what an active-stereo camera returns.
Each effect and its source:

* **Axial noise** grows with the square of the distance and near grazing incidence. The form and
  default coefficients are those Nguyen, Izadi and Lovell fitted to a structured-light sensor
  ("Modeling Kinect Sensor Noise for Improved 3D Reconstruction and Tracking", 3DIMPVT 2012,
  eq. 2): ``sigma_z(z, theta) = a + b (z - c)^2 + k / sqrt(z) * theta^2 / (pi/2 - theta)^2``
  with ``a = 1 mm`` (Nguyen: 1.2 mm), ``b = 1.9 mm/m^2``, ``c = 0.4 m``, ``k = 0.1 mm``.
  Stereo depth error grows as ``z^2`` for the same reason (a fixed sub-pixel disparity error,
  Grunnet-Jepsen et al., "Tuning Depth Cameras for Best Performance", Intel white paper, 2018),
  and Ahn et al. ("Analysis and Noise Modeling of the Intel RealSense D435 for Mobile Robots",
  UR 2019) report the D435's axial noise as quadratic in distance, of this magnitude (about
  1-3 mm RMS between 0.4 and 1 m on a flat target). The noise is spatially correlated over a
  pixel or two, as stereo matching over a window makes it.
* **Disparity quantisation**: the D4 ASIC reports disparity in 1/32-pixel steps, so depth takes
  values ``f B / (k / 32)`` whose spacing grows as ``z^2 / (32 f B)`` (D435 baseline
  ``B = 50 mm``).
* **Depth-unit quantisation**: the 16-bit depth stream counts in 1 mm units by default.
* **Stereo occlusion shadows**: depth is referenced to the left imager and the right imager
  sits ``B`` to its right (+x), so background just left of a foreground object is hidden from
  the right imager and comes back empty. The band is ``f B (1/z_fg - 1/z_bg)`` pixels wide,
  computed exactly per row. (The invalid band at the left image border is not modelled: in a
  colour-aligned image the wider depth field of view puts it outside the colour frame.)
* **Edge dropout**: pixels at large depth discontinuities (mixed foreground/background matching
  windows) are dropped with a probability, as the D4's edge/"second peak" filters do.
* **Grazing-angle dropout**: the projected pattern and texture vanish when the surface is seen
  edge-on; the probability of a missing return ramps from 0 at 70 degrees to 1 at 85 degrees
  between the viewing ray and the normal.
* **Missing returns**: isolated random holes and small blobs (specular or dark patches).
* **Range limits**: nothing nearer than the minimum range or beyond the maximum range.

Everything is a pure function of its inputs and of ``rng``, so a seeded generator reproduces the
same noisy image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scenecomplete.geometry.camera import pixel_rays
from scenecomplete.model import CameraIntrinsics


@dataclass(frozen=True)
class DepthNoiseParams:
    """Parameters of :func:`apply_depth_noise`; lengths in metres, angles in degrees."""

    axial_sigma_floor_m: float = 0.001
    """``a``: axial standard deviation at the reference distance."""
    axial_sigma_quadratic_m: float = 0.0019
    """``b``: growth of the axial standard deviation, metres per (metre)^2 away from ``c``."""
    axial_reference_distance_m: float = 0.4
    """``c``: distance of the smallest axial noise."""
    axial_angle_term_m: float = 0.0001
    """``k``: weight of Nguyen's grazing-angle term (0 disables it)."""
    noise_correlation_px: float = 1.0
    """Standard deviation of the Gaussian that correlates the axial noise across pixels (0: i.i.d.)."""

    baseline_m: float = 0.050
    """Stereo baseline ``B`` of the D435."""
    stereo_focal_px: float | None = None
    """Focal length of the stereo imagers in pixels of this image; None uses the image's ``fx``."""
    disparity_step_px: float = 1.0 / 32.0
    """Sub-pixel resolution of the reported disparity (0 disables disparity quantisation)."""
    depth_unit_m: float = 0.001
    """Unit of the 16-bit depth stream (0 disables unit quantisation)."""

    stereo_shadows: bool = True
    """Drop background pixels the right imager cannot see (occlusion shadows left of objects)."""
    edge_jump_m: float = 0.01
    """A depth jump to any 8-neighbour larger than this (or 2% of the depth) marks an edge pixel."""
    edge_width_px: int = 1
    """Edge bands are dilated to this half-width in pixels."""
    edge_dropout_prob: float = 0.5
    """Probability that an edge pixel returns nothing."""
    grazing_start_deg: float = 70.0
    """Incidence angle (ray to normal) where grazing dropout starts."""
    grazing_full_deg: float = 85.0
    """Incidence angle beyond which no return comes back."""
    random_dropout_prob: float = 0.001
    """Probability of an isolated missing pixel."""
    blob_dropout_fraction: float = 0.002
    """Fraction of the image covered by small hole blobs."""
    blob_size_px: float = 3.0
    """Typical blob radius in pixels."""
    lateral_sigma_px: float = 0.0
    """Standard deviation of a per-pixel lateral jitter (nearest-neighbour resampling); 0: off."""
    min_depth_m: float = 0.11
    """Minimum range (D435 at 640x480 is about 0.1-0.2 m)."""
    max_depth_m: float = 3.0
    """Maximum range kept."""

    def axial_sigma(self, depth_m: np.ndarray, incidence_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial standard deviation in metres for depths ``depth_m`` and incidence angles in radians."""
        z = np.asarray(depth_m, dtype=np.float64)
        theta = np.clip(np.asarray(incidence_rad, dtype=np.float64), 0.0, math.radians(89.0))
        sigma = self.axial_sigma_floor_m + self.axial_sigma_quadratic_m * (z - self.axial_reference_distance_m) ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            angle = self.axial_angle_term_m / np.sqrt(np.maximum(z, 1e-6)) * theta**2 / (np.pi / 2 - theta) ** 2
        return sigma + angle


NOISELESS = DepthNoiseParams(
    axial_sigma_floor_m=0.0,
    axial_sigma_quadratic_m=0.0,
    axial_angle_term_m=0.0,
    disparity_step_px=0.0,
    depth_unit_m=0.0,
    stereo_shadows=False,
    edge_dropout_prob=0.0,
    grazing_start_deg=90.0,
    grazing_full_deg=90.0,
    random_dropout_prob=0.0,
    blob_dropout_fraction=0.0,
    min_depth_m=0.0,
    max_depth_m=float("inf"),
)
"""Parameters under which :func:`apply_depth_noise` returns the input unchanged."""


def incidence_angles(normals: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """``(H, W)`` angle in radians between each pixel's viewing ray and the surface normal.

    Args:
        normals: ``(H, W, 3)`` camera-frame unit normals (either orientation); zero where unknown.
        intrinsics: the camera.

    Returns:
        Angles in ``[0, pi/2]``; 0 where the normal is unknown.
    """
    rays = pixel_rays(intrinsics)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    n = np.asarray(normals, dtype=np.float64)
    length = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.abs(np.sum(rays * n, axis=-1)) / length
    cosine = np.where(length > 1e-9, np.clip(cosine, 0.0, 1.0), 1.0)
    return np.arccos(cosine)


def stereo_shadow_mask(depth: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """``(H, W)`` bool: pixels the right imager of a stereo pair cannot see.

    The right imager is ``baseline_m`` to the right (+x) of the reference camera, so a pixel at
    column ``u`` appears at ``u - f B / z`` there. It is hidden when some pixel to its right lands
    at or left of that position with a smaller depth.

    Args:
        depth: ``(H, W)`` metres, 0 or non-finite where there is no surface (never occludes).
        focal_px: focal length in pixels of this image.
        baseline_m: stereo baseline.
    """
    z = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0)
    columns = np.arange(z.shape[1], dtype=np.float64)[None, :]
    disparity = np.where(valid, focal_px * baseline_m / np.where(valid, z, 1.0), 0.0)
    right_position = columns - disparity
    # Smallest right-image position of any pixel strictly to the right of each pixel.
    suffix_min = np.minimum.accumulate(right_position[:, ::-1], axis=1)[:, ::-1]
    to_the_right = np.concatenate([suffix_min[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
    # Half a pixel of slack: on a continuous slanted surface neighbours never overtake by more.
    return valid & (to_the_right < right_position - 0.5)


def depth_edge_mask(depth: np.ndarray, jump_m: float, relative_jump: float = 0.02) -> np.ndarray:
    """``(H, W)`` bool: valid pixels with an 8-neighbour whose depth differs by more than the threshold.

    The threshold is ``max(jump_m, relative_jump * z)``; neighbours without depth are ignored.
    """
    z = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0)
    padded = np.pad(np.where(valid, z, np.nan), 1, constant_values=np.nan)
    height, width = z.shape
    largest_jump = np.zeros_like(z)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == 0 and du == 0:
                continue
            neighbour = padded[1 + dv : 1 + dv + height, 1 + du : 1 + du + width]
            jump = np.abs(neighbour - z)
            largest_jump = np.fmax(largest_jump, np.where(np.isnan(jump), 0.0, jump))
    threshold = np.maximum(jump_m, relative_jump * np.where(valid, z, 0.0))
    return valid & (largest_jump > threshold)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    if radius <= 0:
        return mask
    import cv2

    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def _correlated_normal(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Unit-variance Gaussian noise, smoothed by a Gaussian of ``sigma_px`` and renormalised."""
    white = rng.standard_normal(shape)
    if sigma_px <= 0:
        return white
    import cv2

    size = int(2 * math.ceil(3 * sigma_px) + 1)
    smooth = cv2.GaussianBlur(white, (size, size), sigmaX=sigma_px, borderType=cv2.BORDER_REFLECT)
    # Blurring white noise scales its standard deviation by the root of the sum of squared
    # kernel weights; for the separable kernel k k^T that root is sum(k^2).
    kernel_1d = cv2.getGaussianKernel(size, sigma_px)
    return smooth / float(np.sum(kernel_1d**2))


def _blob_mask(rng: np.random.Generator, shape: tuple[int, int], fraction: float, size_px: float) -> np.ndarray:
    if fraction <= 0:
        return np.zeros(shape, dtype=bool)
    field = _correlated_normal(rng, shape, size_px)
    threshold = np.quantile(field, 1.0 - fraction)
    return field > threshold


def apply_depth_noise(
    depth: np.ndarray,
    normals: np.ndarray,
    intrinsics: CameraIntrinsics,
    rng: np.random.Generator,
    params: DepthNoiseParams | None = None,
) -> np.ndarray:
    """A noisy, RealSense-like depth image from an exact one.

    Args:
        depth: ``(H, W)`` exact depth in metres (z along the optical axis), 0 where no surface.
        normals: ``(H, W, 3)`` camera-frame surface normals (unit, either orientation), 0 where
            no surface; used for the grazing-angle effects.
        intrinsics: the camera of both images.
        rng: the only source of randomness (``np.random.default_rng(seed)``).
        params: the noise model; defaults to :class:`DepthNoiseParams()`.

    Returns:
        ``(H, W)`` float32 metres, 0 where the simulated sensor returned nothing.
    """
    params = params or DepthNoiseParams()
    z = np.asarray(depth, dtype=np.float64)
    if z.shape != intrinsics.shape:
        raise ValueError(f"depth shape {z.shape} does not match camera {intrinsics.shape}")
    if np.shape(normals) != (*z.shape, 3):
        raise ValueError(f"normals must be {(*z.shape, 3)}, got {np.shape(normals)}")
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    shape = z.shape
    theta = incidence_angles(normals, intrinsics)
    focal = params.stereo_focal_px if params.stereo_focal_px is not None else intrinsics.fx

    # Every random draw happens unconditionally and in a fixed order, so changing one parameter
    # (say, switching shadows off) does not reshuffle the noise of the other effects.
    axial_unit = _correlated_normal(rng, shape, params.noise_correlation_px)
    edge_draw = rng.random(shape)
    grazing_draw = rng.random(shape)
    random_draw = rng.random(shape)
    blobs = _blob_mask(rng, shape, params.blob_dropout_fraction, params.blob_size_px)
    lateral = rng.standard_normal((2, *shape)) * params.lateral_sigma_px

    dropped = np.zeros(shape, dtype=bool)
    if params.stereo_shadows:
        dropped |= stereo_shadow_mask(z, focal, params.baseline_m)
    if params.edge_dropout_prob > 0:
        edges = _dilate(depth_edge_mask(z, params.edge_jump_m), params.edge_width_px - 1)
        dropped |= edges & (edge_draw < params.edge_dropout_prob)
    if params.grazing_full_deg < 90.0 or params.grazing_start_deg < 90.0:
        start, full = math.radians(params.grazing_start_deg), math.radians(params.grazing_full_deg)
        ramp = np.clip((theta - start) / max(full - start, 1e-9), 0.0, 1.0)
        dropped |= grazing_draw < ramp
    dropped |= random_draw < params.random_dropout_prob
    dropped |= blobs

    noisy = z + params.axial_sigma(z, theta) * axial_unit
    if params.lateral_sigma_px > 0:
        rows = np.clip(np.rint(np.arange(shape[0])[:, None] + lateral[0]), 0, shape[0] - 1).astype(int)
        cols = np.clip(np.rint(np.arange(shape[1])[None, :] + lateral[1]), 0, shape[1] - 1).astype(int)
        noisy, valid = noisy[rows, cols], valid[rows, cols]
        dropped = dropped[rows, cols]
    if params.disparity_step_px > 0:
        with np.errstate(divide="ignore"):
            disparity = focal * params.baseline_m / np.where(noisy > 0, noisy, np.inf)
        steps = np.maximum(np.rint(disparity / params.disparity_step_px), 1.0)
        noisy = focal * params.baseline_m / (steps * params.disparity_step_px)
    if params.depth_unit_m > 0:
        noisy = np.rint(noisy / params.depth_unit_m) * params.depth_unit_m
    keep = valid & ~dropped & (noisy >= params.min_depth_m) & (noisy <= params.max_depth_m) & (noisy > 0)
    return np.where(keep, noisy, 0.0).astype(np.float32)


def disparity_depth_step(depth_m: np.ndarray | float, focal_px: float, params: DepthNoiseParams) -> np.ndarray:
    """Spacing in metres of the depths a disparity-quantised sensor can report near ``depth_m``."""
    z = np.asarray(depth_m, dtype=np.float64)
    return z**2 * params.disparity_step_px / (focal_px * params.baseline_m)
