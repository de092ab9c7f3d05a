"""The camera's free-space (visibility) model.

A depth camera that measured depth ``D`` at a pixel saw the whole ray through that pixel empty
up to ``D``. So a point at depth ``z`` that projects to a pixel with a valid measurement is

- **known empty** when ``z`` is in front of the seen surface by more than a margin,
- **occluded** otherwise (it is on or behind the first surface: behind this object's own
  front, behind another object, or below the table),
- **unknown** when it projects outside the image or to a pixel with no measurement.

Only "known empty" is evidence against a shape; the other two allow it. The depth used is made
conservative first, so noise and silhouette pixels do not carve real objects: a median filter
removes speckle, and a small minimum filter makes each pixel report the nearest surface of its
neighbourhood (a point just beside a silhouette is not called empty because the ray next to it
reached the far table). Small holes outside every object mask (the dropouts that real stereo
sensors leave at depth edges) are filled with the farthest depth around them, since there the
ray most likely reached the background.

**The table is known exactly.** Where a pixel outside every object mask sees the table (its
depth within ``table_tolerance`` of the fitted plane, in height), the ray is known empty down to
the plane itself, not to the noisy measurement minus the sensor margin: a point there is empty
when it is more than ``table_margin`` (metres of height) above the plane. This is what carves
the lowest few millimetres of an object's footprint hull that the object does not cover (the
gap between a pair of scissors' blades, a plate's rim, the space beside a can), which the
sensor margin alone can never carve.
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
        seen_depth: ``(H, W)`` float32, metres: the conservative seen depth of each pixel; 0
            where nothing is known.
        free_until: ``(H, W)`` float32, metres: along each pixel's ray the space is known empty
            up to this depth (the seen depth less the pixel's margin); 0 where nothing is known.
        intrinsics: the camera.
        margin: metres a point must lie in front of a measured (non-table) surface to be empty.
    """

    seen_depth: np.ndarray
    free_until: np.ndarray
    intrinsics: CameraIntrinsics
    margin: float

    def _pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = pts[:, 2]
        in_front = z > 1e-6
        safe_z = np.where(in_front, z, 1.0)
        u = np.floor(self.intrinsics.fx * pts[:, 0] / safe_z + self.intrinsics.cx + 0.5).astype(np.int64)
        v = np.floor(self.intrinsics.fy * pts[:, 1] / safe_z + self.intrinsics.cy + 0.5).astype(np.int64)
        height, width = self.seen_depth.shape
        inside = in_front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
        return z, u, v, inside

    def gap(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` seen depth minus the depth of ``(N, 3)`` camera-frame points, metres.

        Positive means the camera saw past the point; NaN where nothing is known (outside the
        image, behind the camera, or at a pixel without a measurement).
        """
        z, u, v, inside = self._pixels(points)
        seen = np.zeros(len(z))
        seen[inside] = self.seen_depth[v[inside], u[inside]]
        known = inside & (seen > 0)
        return np.where(known, seen - z, np.nan)

    def is_free(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the camera saw these ``(N, 3)`` camera-frame points empty."""
        z, u, v, inside = self._pixels(points)
        until = np.zeros(len(z))
        until[inside] = self.free_until[v[inside], u[inside]]
        return inside & (until > 0) & (z < until)

    def pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat pixel index ``(N,)`` (``v * W + u``, -1 outside the image) and depth ``(N,)`` of
        ``(N, 3)`` camera-frame points: lets a caller test many masks against the same points."""
        z, u, v, inside = self._pixels(points)
        width = self.seen_depth.shape[1]
        return np.where(inside, v * width + u, -1), z


def table_depth(intrinsics: CameraIntrinsics, table_plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(H, W)`` depth at which each pixel's ray meets the plane (``inf`` where it does not, in
    front of the camera), and ``(H, W)`` metres of depth per metre of height above it."""
    plane = np.asarray(table_plane, dtype=np.float64).reshape(4)
    scale = np.linalg.norm(plane[:3])
    normal, offset = plane[:3] / scale, plane[3] / scale
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    # A pixel's ray is z * r, r = ((u - cx) / fx, (v - cy) / fy, 1); its height is z (n . r) + d.
    slope = normal[0] * (u - intrinsics.cx) / intrinsics.fx + normal[1] * (v - intrinsics.cy) / intrinsics.fy + normal[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(slope < -1e-6, -offset / slope, np.inf)
        per_height = np.where(slope < -1e-6, 1.0 / -slope, np.inf)
    depth = np.where(depth > 0, depth, np.inf)
    return depth.astype(np.float32), per_height.astype(np.float32)


def free_space_from_depth(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    object_masks: np.ndarray | None = None,
    *,
    margin: float = 0.005,
    median_size: int = 5,
    nearest_size: int = 3,
    hole_fill_size: int = 7,
    table_plane: np.ndarray | None = None,
    table_margin: float = 0.002,
    table_tolerance: float = 0.003,
) -> FreeSpace:
    """Build the free-space model of a frame.

    Args:
        depth: ``(H, W)`` metres, 0 or non-finite where the sensor returned nothing.
        intrinsics: the camera of ``depth``.
        object_masks: optional ``(K, H, W)`` bool visible masks; holes inside them are never
            filled with background depth, and their pixels are never taken for the table.
        margin: see :class:`FreeSpace`.
        median_size: median filter aperture (3 or 5) against speckle noise.
        nearest_size: minimum-filter window, pixels: each pixel keeps its neighbourhood's
            nearest surface, so silhouettes are not eroded by carving.
        hole_fill_size: window of the farthest-depth fill of holes outside the object masks
            (0 disables it).
        table_plane: optional ``(4,)`` table plane (normal up); see the module docstring.
        table_margin: metres of height above the table from which a table ray is empty.
        table_tolerance: a pixel whose seen surface is within this height of the table (and
            outside every mask) sees the table.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    clean = np.where(valid, depth, 0.0).astype(np.float32)
    if median_size > 1:
        smoothed = cv2.medianBlur(clean, median_size)
        # The median of a mostly-empty window is 0; such pixels keep their own value.
        clean = np.where(valid & (smoothed > 0), smoothed, clean)
    outside_objects = np.ones(depth.shape, bool)
    if object_masks is not None and len(object_masks):
        outside_objects = ~np.any(object_masks, axis=0)
    if hole_fill_size > 1:
        farthest = cv2.dilate(clean, np.ones((hole_fill_size, hole_fill_size), np.uint8))
        fill = ~valid & outside_objects & (farthest > 0)
        clean = np.where(fill, farthest, clean)
    known = clean > 0
    until = np.where(known, clean - margin, 0.0).astype(np.float32)
    if table_plane is not None:
        plane_depth, per_height = table_depth(intrinsics, table_plane)
        sees_table = known & outside_objects & np.isfinite(plane_depth)
        sees_table &= np.abs(clean - plane_depth) <= table_tolerance * per_height
        until = np.where(sees_table, plane_depth - table_margin * per_height, until).astype(np.float32)
        clean = np.where(sees_table, plane_depth, clean).astype(np.float32)
    if nearest_size > 1:
        kernel = np.ones((nearest_size, nearest_size), np.uint8)
        as_far = np.where(known, clean, np.inf).astype(np.float32)
        nearest = cv2.erode(as_far, kernel)
        clean = np.where(known & np.isfinite(nearest), nearest, 0.0).astype(np.float32)
        until_far = np.where(known, until, np.inf).astype(np.float32)
        until_near = cv2.erode(until_far, kernel)
        until = np.where(known & np.isfinite(until_near), until_near, 0.0).astype(np.float32)
    until = np.maximum(until, 0.0).astype(np.float32)
    return FreeSpace(seen_depth=clean, free_until=until, intrinsics=intrinsics, margin=float(margin))
