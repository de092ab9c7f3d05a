"""6-DoF rigid poses: 4x4 object-to-camera transforms."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

_ORTHONORMAL_TOLERANCE = 1e-4


class Pose(BaseModel):
    """A rigid transform stored as a row-major 4x4 matrix (object frame to camera frame, metres)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    matrix: tuple[tuple[float, float, float, float], ...] = Field(
        description="Row-major 4x4 homogeneous transform, translation in metres."
    )

    @field_validator("matrix")
    @classmethod
    def _rigid(cls, value: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
        m = np.asarray(value, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"pose must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("pose contains NaN or infinity")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"last row of a pose must be [0, 0, 0, 1], got {m[3].tolist()}")
        rotation = m[:3, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=_ORTHONORMAL_TOLERANCE):
            raise ValueError("rotation part of the pose is not orthonormal")
        if np.linalg.det(rotation) < 0:
            raise ValueError("rotation part of the pose is a reflection (determinant < 0)")
        return value

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "Pose":
        """Build from a 4x4 array."""
        m = np.asarray(matrix, dtype=np.float64)
        # The validator checks the shape; ``tolist`` gives the same Python floats as ``float(v)``.
        return cls.model_validate({"matrix": m.tolist()})

    @classmethod
    def from_rotation_translation(cls, rotation: np.ndarray, translation: np.ndarray) -> "Pose":
        """Build from a 3x3 rotation and a 3-vector translation in metres."""
        m = np.eye(4)
        m[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
        return cls.from_matrix(m)

    @classmethod
    def identity(cls) -> "Pose":
        return cls.from_matrix(np.eye(4))

    def as_matrix(self) -> np.ndarray:
        """The pose as a fresh 4x4 float64 array."""
        return np.array(self.matrix, dtype=np.float64)

    @property
    def rotation(self) -> np.ndarray:
        return self.as_matrix()[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.as_matrix()[:3, 3]

    def inverse(self) -> "Pose":
        m = self.as_matrix()
        inv = np.eye(4)
        inv[:3, :3] = m[:3, :3].T
        inv[:3, 3] = -m[:3, :3].T @ m[:3, 3]
        return Pose.from_matrix(inv)

    def compose(self, other: "Pose") -> "Pose":
        """``self @ other``: apply ``other`` first, then ``self``."""
        return Pose.from_matrix(self.as_matrix() @ other.as_matrix())

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform ``(N, 3)`` points from the object frame to the camera frame."""
        m = self.as_matrix()
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return pts @ m[:3, :3].T + m[:3, 3]
