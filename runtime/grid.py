"""The ego grid of docs/ARCHITECTURE.md §2: a UAV-centred box, x along heading, y left, z up, indexed [X, Y, Z]."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EgoGrid:
    """Voxel grid centred on the UAV's ground projection; z = 0 is the bottom of the ground layer."""

    shape: tuple[int, int, int]  # cells along x (forward), y (left), z (up)
    voxel_size: tuple[float, float, float]  # metres per cell along x, y, z

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or any(int(n) != n or n <= 0 for n in self.shape):
            raise ValueError(f"grid shape must be three positive integers, got {self.shape}")
        if len(self.voxel_size) != 3 or any(not (s > 0) for s in self.voxel_size):
            raise ValueError(f"voxel size must be three positive numbers, got {self.voxel_size}")

    @property
    def extent(self) -> tuple[float, float, float]:
        """Size of the grid in metres along x, y, z."""
        return tuple(n * s for n, s in zip(self.shape, self.voxel_size))  # type: ignore[return-value]

    @property
    def lower(self) -> np.ndarray:
        """Ego coordinates of the grid's lower corner [3]: (-X/2, -Y/2, 0)."""
        ex, ey, _ = self.extent
        return np.array([-ex / 2.0, -ey / 2.0, 0.0])

    def centers(self) -> np.ndarray:
        """Ego coordinates of every voxel centre, float64 [X, Y, Z, 3]."""
        axes = [(np.arange(n) + 0.5) * s + lo for n, s, lo in zip(self.shape, self.voxel_size, self.lower)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_of(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel indices int64 [..., 3] of ego points [..., 3], and a bool [...] of those inside the grid."""
        idx = np.floor((points_ego - self.lower) / np.asarray(self.voxel_size)).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)
        return idx, inside
