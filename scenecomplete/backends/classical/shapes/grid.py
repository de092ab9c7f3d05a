"""The axis-aligned voxel grid the classical shape fits work on, in the support frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """An axis-aligned voxel grid in the support frame.

    Attributes:
        origin: ``(3,)`` frame coordinates of the centre of voxel ``(0, 0, 0)``, metres.
        voxel: edge length, metres.
        shape: ``(nx, ny, nz)``.
    """

    origin: np.ndarray
    voxel: float
    shape: tuple[int, int, int]

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Voxel-centre coordinates along x, y and z, ``(nx,)``, ``(ny,)``, ``(nz,)``."""
        return tuple(self.origin[i] + self.voxel * np.arange(self.shape[i]) for i in range(3))

    def centers(self) -> np.ndarray:
        """``(nx, ny, nz, 3)`` voxel centres in frame coordinates."""
        x, y, z = self.axes()
        return np.stack(np.meshgrid(x, y, z, indexing="ij"), axis=-1)

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel indices ``(N, 3)`` of ``(N, 3)`` frame points and the ``(N,)`` in-grid mask."""
        idx = np.floor((np.asarray(points) - self.origin) / self.voxel + 0.5).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        return idx, inside

    def continuous_index(self, points: np.ndarray) -> np.ndarray:
        """``(3, N)`` fractional voxel coordinates, for ``ndimage.map_coordinates``."""
        return ((np.asarray(points) - self.origin) / self.voxel).T
