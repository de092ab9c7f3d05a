"""Pinhole projection and back-projection (OpenCV frame: x right, y down, z forward; metres)."""

from __future__ import annotations

import numpy as np

from scenecomplete.model import CameraIntrinsics


def backproject(depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray | None = None) -> np.ndarray:
    """Lift depth pixels to camera-frame points.

    Args:
        depth: ``(H, W)`` metres; non-finite or non-positive pixels are skipped.
        intrinsics: the camera of ``depth``.
        mask: optional ``(H, W)`` bool selecting pixels.

    Returns:
        ``(N, 3)`` float64 points, row-major pixel order.
    """
    depth = np.asarray(depth)
    if depth.shape != intrinsics.shape:
        raise ValueError(f"depth shape {depth.shape} does not match camera {intrinsics.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask shape {mask.shape} does not match depth {depth.shape}")
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


def pixel_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """``(H, W, 3)`` ray directions with z = 1 through every pixel centre."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    return np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(u.shape)], axis=-1
    )


def project(points: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project ``(N, 3)`` camera-frame points.

    Returns:
        ``(N, 2)`` float pixel coordinates ``(u, v)`` and ``(N,)`` depths ``z``; points with
        ``z <= 0`` get NaN coordinates.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > 0, intrinsics.fx * pts[:, 0] / z + intrinsics.cx, np.nan)
        v = np.where(z > 0, intrinsics.fy * pts[:, 1] / z + intrinsics.cy, np.nan)
    return np.stack([u, v], axis=1), z
