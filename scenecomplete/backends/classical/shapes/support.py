"""The support frame: an object-centred frame standing on the table.

Axes (right-handed): z along the table normal (up), x along the camera's viewing direction
projected onto the table (so the hidden back of an object is at larger x), y = z × x. The origin
is on the table plane below the object. All shape families work in this frame, where "no volume
below the table" is simply ``z >= 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_CAMERA_FORWARD = np.array([0.0, 0.0, 1.0])
_CAMERA_UP = np.array([0.0, -1.0, 0.0])


@dataclass(frozen=True, eq=False)
class SupportFrame:
    """A rigid frame in the camera frame.

    Attributes:
        rotation: ``(3, 3)`` columns are the frame's x, y, z axes in camera coordinates.
        origin: ``(3,)`` the frame's origin in camera coordinates, metres (on the table plane
            when ``has_table``).
        has_table: whether z = 0 is a real support plane (otherwise it is the lowest observed
            point, and nothing may be assumed to rest on it).
    """

    rotation: np.ndarray
    origin: np.ndarray
    has_table: bool

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` camera-frame points to ``(N, 3)`` frame coordinates."""
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.rotation

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` frame coordinates to camera-frame points."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.origin

    @property
    def camera_center(self) -> np.ndarray:
        """``(3,)`` the camera centre in frame coordinates."""
        return self.to_local(np.zeros((1, 3)))[0]

    @property
    def matrix(self) -> np.ndarray:
        """``(4, 4)`` frame-to-camera transform."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.origin
        return m


def _horizontal(direction: np.ndarray, up: np.ndarray) -> np.ndarray | None:
    flat = direction - (direction @ up) * up
    norm = np.linalg.norm(flat)
    return flat / norm if norm > 1e-6 else None


def support_frame(points: np.ndarray, table_plane: np.ndarray | None) -> SupportFrame:
    """The support frame under an object's ``(N, 3)`` camera-frame points (N >= 1).

    With a table plane ``(4,)`` ``n . x + d = 0`` (n up), the origin is the foot of the points'
    median on the plane. Without one, "up" is the camera's -y axis and z = 0 the lowest point
    (1st percentile), which is only a reference height, not a support.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    centre = np.median(points, axis=0)
    if table_plane is not None:
        plane = np.asarray(table_plane, dtype=np.float64).reshape(4)
        scale = np.linalg.norm(plane[:3])
        up, offset = plane[:3] / scale, plane[3] / scale
        origin = centre - (centre @ up + offset) * up
    else:
        up = _CAMERA_UP
        heights = points @ up
        origin = centre - (centre @ up - np.quantile(heights, 0.01)) * up
    # Looking straight down there is no "away" direction; the image's up direction stands in.
    forward = _horizontal(_CAMERA_FORWARD, up)
    if forward is None:
        forward = _horizontal(-_CAMERA_UP, up)
    assert forward is not None  # the camera's forward and up are orthogonal: ``up`` is parallel to at most one
    side = np.cross(up, forward)
    return SupportFrame(
        rotation=np.stack([forward, side, up], axis=1), origin=origin, has_table=table_plane is not None
    )
