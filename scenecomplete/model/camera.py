"""Pinhole camera intrinsics (OpenCV convention: x right, y down, z forward)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class CameraIntrinsics(BaseModel):
    """A pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fx: float = Field(description="Focal length along x, pixels (> 0).")
    fy: float = Field(description="Focal length along y, pixels (> 0).")
    cx: float = Field(description="Principal point x, pixels.")
    cy: float = Field(description="Principal point y, pixels.")
    width: int = Field(gt=0, description="Image width, pixels.")
    height: int = Field(gt=0, description="Image height, pixels.")

    @field_validator("fx", "fy", "cx", "cy")
    @classmethod
    def _finite(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("must be finite")
        return value

    @field_validator("fx", "fy")
    @classmethod
    def _positive_focal(cls, value: float) -> float:
        if value <= 0:
            raise ValueError(f"focal length must be positive, got {value}")
        return value

    @model_validator(mode="after")
    def _principal_point_plausible(self) -> "CameraIntrinsics":
        # A principal point far outside the image is a sign of swapped rows/columns or units.
        if not (-self.width <= self.cx <= 2 * self.width and -self.height <= self.cy <= 2 * self.height):
            raise ValueError(
                f"principal point ({self.cx}, {self.cy}) is far outside a {self.width}x{self.height} image"
            )
        return self

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "CameraIntrinsics":
        """Build from a 3x3 matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (skew ignored)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsic matrix must be 3x3, got shape {K.shape}")
        # A transposed matrix (principal point in the last row) would otherwise pass quietly.
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or not np.allclose([K[1, 0], K[2, 0], K[2, 1]], 0.0):
            raise ValueError(f"intrinsic matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape as ``(height, width)``."""
        return (self.height, self.width)

    def scaled(self, factor: float) -> "CameraIntrinsics":
        """The same camera for an image resized by ``factor`` (pixel-centre convention)."""
        return CameraIntrinsics(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
        )
