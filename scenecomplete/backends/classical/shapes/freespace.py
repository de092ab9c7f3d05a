"""The camera's free-space (visibility) model.

A depth camera that measured depth ``D`` at a pixel saw the whole ray through that pixel empty
up to ``D``. So a point at depth ``z`` that projects to a pixel with a valid measurement is

- **known empty** when ``D > z + margin`` (the camera saw past it),
- **occluded** when ``D <= z + margin`` (it is on or behind the first surface: behind this
  object's own front, behind another object, or below the table),
- **unknown** when it projects outside the image or to a pixel with no measurement.

Only "known empty" is evidence against a shape; the other two allow it. The depth used is made
conservative first, so noise and silhouette pixels do not carve real objects: a median filter
removes speckle, and a small minimum filter makes each pixel report the nearest surface of its
neighbourhood (a point just beside a silhouette is not called empty because the ray next to it
reached the far table). Small holes outside every object mask (the dropouts that real stereo
sensors leave at depth edges) are filled with the farthest depth around them, since there the
ray most likely reached the background.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from scenecomplete.model import CameraIntrinsics


@dataclass(frozen=True, eq=False)
class FreeSpace:
    """What the camera saw empty.

    Attributes:
        seen_depth: ``(H, W)`` float32, metres: along each pixel's ray the space is known empty
            up to this depth; 0 where nothing is known.
        intrinsics: the camera.
        margin: metres a point must lie in front of the seen depth to count as empty (noise).
    """

    seen_depth: np.ndarray
    intrinsics: CameraIntrinsics
    margin: float

    def gap(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` seen depth minus the depth of ``(N, 3)`` camera-frame points, metres.

        Positive means the camera saw past the point; NaN where nothing is known (outside the
        image, behind the camera, or at a pixel without a measurement).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = pts[:, 2]
        in_front = z > 1e-6
        safe_z = np.where(in_front, z, 1.0)
        u = np.floor(self.intrinsics.fx * pts[:, 0] / safe_z + self.intrinsics.cx + 0.5).astype(np.int64)
        v = np.floor(self.intrinsics.fy * pts[:, 1] / safe_z + self.intrinsics.cy + 0.5).astype(np.int64)
        height, width = self.seen_depth.shape
        inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        seen = np.zeros(len(pts))
        seen[inside] = self.seen_depth[v[inside], u[inside]]
        known = inside & (seen > 0)
        return np.where(known, seen - z, np.nan)

    def is_free(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the camera saw these ``(N, 3)`` camera-frame points empty."""
        with np.errstate(invalid="ignore"):
            return self.gap(points) > self.margin


def free_space_from_depth(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    object_masks: np.ndarray | None = None,
    *,
    margin: float = 0.005,
    median_size: int = 5,
    nearest_size: int = 3,
    hole_fill_size: int = 7,
) -> FreeSpace:
    """Build the free-space model of a frame.

    Args:
        depth: ``(H, W)`` metres, 0 or non-finite where the sensor returned nothing.
        intrinsics: the camera of ``depth``.
        object_masks: optional ``(K, H, W)`` bool visible masks; holes inside them are never
            filled with background depth.
        margin: see :class:`FreeSpace`.
        median_size: median filter aperture (3 or 5) against speckle noise.
        nearest_size: minimum-filter window, pixels: each pixel keeps its neighbourhood's
            nearest surface, so silhouettes are not eroded by carving.
        hole_fill_size: window of the farthest-depth fill of holes outside the object masks
            (0 disables it).
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    clean = np.where(valid, depth, 0.0).astype(np.float32)
    if median_size > 1:
        smoothed = cv2.medianBlur(clean, median_size)
        # The median of a mostly-empty window is 0; such pixels keep their own value.
        clean = np.where(valid & (smoothed > 0), smoothed, clean)
    if hole_fill_size > 1:
        outside_objects = ~valid
        if object_masks is not None and len(object_masks):
            outside_objects &= ~np.any(object_masks, axis=0)
        farthest = cv2.dilate(clean, np.ones((hole_fill_size, hole_fill_size), np.uint8))
        fill = outside_objects & (farthest > 0)
        clean = np.where(fill, farthest, clean)
    known = clean > 0
    if nearest_size > 1:
        as_far = np.where(known, clean, np.inf).astype(np.float32)
        nearest = cv2.erode(as_far, np.ones((nearest_size, nearest_size), np.uint8))
        clean = np.where(known & np.isfinite(nearest), nearest, 0.0).astype(np.float32)
    return FreeSpace(seen_depth=clean, intrinsics=intrinsics, margin=float(margin))
