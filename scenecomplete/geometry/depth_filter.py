"""Real-sensor depth clean-up, applied once when a frame enters the pipeline.

:func:`filter_depth` removes two kinds of false measurement from a depth image and leaves every
other pixel exactly as it was:

* **Flying (mixed) pixels.** At a depth edge the sensor's matching window or spot covers both
  surfaces and returns a depth between them, a band of 1-3 pixels floating in free space. A
  pixel is removed when, within ``flying_radius_px`` along any of the 8 pixel directions, it has
  a valid neighbour clearly *nearer* and one clearly *farther* than itself: it belongs to
  neither side. "Clearly" is ``k * sigma(z)`` (the sensor's noise, ``sigma0 + b z^2``: stereo
  and structured-light error grows with the square of the range) plus the depth a real surface
  seen at up to ``max_surface_angle_deg`` from the viewing ray can change over that many pixels
  (``distance_px * z / fx * tan(angle)``). Pixels of either true surface have neighbours on one
  side only and stay, so edges are not eroded, and slanted surfaces (the table seen obliquely)
  stay because their steps are within the slope allowance.

  This "mixed pixel" test was chosen over a pure grazing-angle test (remove where the local
  normal is near-perpendicular to the ray) because normals from a 3x3 window are themselves
  unreliable at exactly the pixels in question, and the angle test removes the foreground's
  outermost true pixel along with the flyers. The test is vectorised shifts of the image
  (``8 * flying_radius_px`` comparisons), no per-pixel loop.

* **Speckle.** Small blobs of depth, disconnected in depth from everything around them (a
  stray match in a hole, a fragment left floating by the flying-pixel test). Pixels are
  depth-connected when 4-neighbours differ by at most the one-pixel tolerance above; components
  of fewer than ``speckle_max_pixels`` pixels are removed. Components are labelled on a grid of
  twice the resolution whose odd cells are the links between pixels, so one C labelling pass
  does the work.

Holes stay holes: nothing is filled, smoothed or moved. Quantisation (RealSense disparity steps
grow as ``z^2``) is absorbed by the same range-dependent tolerance rather than smoothed away; the
segmenter has its own median. Depth/colour misalignment is not corrected here (see
``docs/sensor-noise.md``).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from scenecomplete.errors import InputError

DEPTH_FILTER_VERSION = "1"
"""Changes whenever :func:`filter_depth` gives a different output for the same parameters; part
of the ingested frame's artifact key."""

_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


class DepthFilterParams(BaseModel):
    """Parameters of :func:`filter_depth`; lengths in metres, angles in degrees."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    noise_sigma0_m: float = Field(
        default=0.001, ge=0.0, description="Range-independent depth noise sigma0: the 1 mm unit of 16-bit depth."
    )
    noise_sigma_z2: float = Field(
        default=0.002,
        ge=0.0,
        description="b of sigma(z) = sigma0 + b*z^2, 1/m (D435 and Kinect-class sensors measure 1.4e-3 to 3e-3).",
    )
    noise_k: float = Field(default=3.0, gt=0.0, description="A depth step beyond k*sigma(z) (plus slope) leaves the surface.")
    max_surface_angle_deg: float = Field(
        default=75.0,
        ge=0.0,
        lt=90.0,
        description="Steepest surface (ray to normal) whose per-pixel depth steps still count as one surface.",
    )
    flying_radius_px: int = Field(
        default=2, ge=1, le=5, description="How far (pixels) the flying-pixel test looks for a nearer and a farther side."
    )
    speckle_max_pixels: int = Field(
        default=50, ge=0, description="Depth-connected blobs with fewer pixels than this are removed (0: off)."
    )
    remove_flying_pixels: bool = Field(default=True, description="Run the flying-pixel test.")


def filter_depth(depth: np.ndarray, fx: float, params: DepthFilterParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Remove flying pixels and speckle from a depth image.

    Args:
        depth: ``(H, W)`` float32 (or float64) metres; 0, NaN or infinite where there is no
            measurement. Negative values are an error.
        fx: horizontal focal length in pixels (> 0); sets how far apart neighbouring pixels'
            surface points are, ``z / fx`` metres at depth ``z``.
        params: thresholds (default :class:`DepthFilterParams`).

    Returns:
        ``(filtered, removed)``: ``(H, W)`` float32 metres with every removed pixel and every
        non-finite input set to 0 and all others unchanged; ``(H, W)`` bool, the pixels that had
        a valid depth and were removed.

    Raises:
        InputError: ``depth`` is not 2-D, not a float array, or has negative values; ``fx`` is
            not a finite positive number.
    """
    params = params or DepthFilterParams()
    z = _check_depth(depth)
    fx = _check_focal(fx)
    valid = z > 0
    sigma = params.noise_sigma0_m + params.noise_sigma_z2 * z * z
    noise = np.float32(params.noise_k) * sigma
    # Depth change per pixel of lateral distance on the steepest surface still called a surface.
    slope = z * np.float32(math.tan(math.radians(params.max_surface_angle_deg)) / fx)

    removed = np.zeros(z.shape, dtype=bool)
    if params.remove_flying_pixels:
        removed |= _flying_pixels(z, valid, noise, slope, params.flying_radius_px)
    kept = np.where(removed, np.float32(0.0), z)
    if params.speckle_max_pixels > 0:
        removed |= _speckle(kept, noise + slope, params.speckle_max_pixels)
        kept = np.where(removed, np.float32(0.0), z)
    return kept, removed


def _check_depth(depth: np.ndarray) -> np.ndarray:
    array = np.asarray(depth)
    if array.ndim != 2:
        raise InputError("depth", f"must be an (H, W) image, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise InputError("depth", f"must be float metres (0 = no depth), got dtype {array.dtype}")
    z = np.where(np.isfinite(array), array, 0.0).astype(np.float32)
    if (z < 0).any():
        raise InputError("depth", "has negative values (expected metres, 0 = no depth)")
    return z


def _check_focal(fx: float) -> float:
    try:
        value = float(fx)
    except (TypeError, ValueError):
        raise InputError("fx", f"expected a focal length in pixels, got {fx!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise InputError("fx", f"focal length must be finite and > 0 pixels, got {fx!r}")
    return value


def _flying_pixels(z: np.ndarray, valid: np.ndarray, noise: np.ndarray, slope: np.ndarray, radius: int) -> np.ndarray:
    """Valid pixels with a clearly nearer and a clearly farther valid neighbour within ``radius``."""
    height, width = z.shape
    padded = np.pad(z, radius)  # zero padding: outside the image counts as no depth
    nearer = np.zeros(z.shape, dtype=bool)
    farther = np.zeros(z.shape, dtype=bool)
    for step in range(1, radius + 1):
        for dv, du in _DIRECTIONS:
            neighbour = padded[radius + dv * step : radius + dv * step + height, radius + du * step : radius + du * step + width]
            allowance = noise + slope * np.float32(step * math.hypot(dv, du))
            difference = neighbour - z
            present = neighbour > 0
            nearer |= present & (difference < -allowance)
            farther |= present & (difference > allowance)
    return valid & nearer & farther


def _speckle(z: np.ndarray, tolerance: np.ndarray, max_pixels: int) -> np.ndarray:
    """Valid pixels in depth-connected components of fewer than ``max_pixels`` pixels."""
    valid = z > 0
    height, width = z.shape
    # Pixels sit at even cells, links between 4-neighbours at the odd cell between them.
    grid = np.zeros((2 * height - 1, 2 * width - 1), dtype=bool)
    grid[::2, ::2] = valid
    limit = np.maximum(tolerance[:, 1:], tolerance[:, :-1])
    grid[::2, 1::2] = valid[:, 1:] & valid[:, :-1] & (np.abs(z[:, 1:] - z[:, :-1]) <= limit)
    limit = np.maximum(tolerance[1:, :], tolerance[:-1, :])
    grid[1::2, ::2] = valid[1:, :] & valid[:-1, :] & (np.abs(z[1:, :] - z[:-1, :]) <= limit)
    labels, _ = ndimage.label(grid)  # default structure: 4-connectivity
    pixel_labels = labels[::2, ::2]
    sizes = np.bincount(pixel_labels.ravel())
    small = sizes[pixel_labels] < max_pixels
    return valid & small
