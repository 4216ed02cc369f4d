"""Per-pixel targets from 3-D labels: where each pixel's ray first meets an occupied voxel.

The depth head of depth-aware attention (models/network/depth.py) learns the camera z-depth of the
first occupied label voxel along the ray through the centre of each cell of the stride-8 feature
map. The labels are all it needs, so every labelled source supervises it (the benchmark, Occ3D-style
labels, `mcop-edge annotate` output), and the target is, at the labels' resolution, the surface
the occupancy loss asks the model to place.
"""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import FREE
from mcop_edge.runtime.grid import EgoGrid

RAYS_PER_CHUNK = 4096  # rays marched together (points in flight: rays × steps × 3 float64)


def cell_centres(cells_hw: tuple[int, int], stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u [h·w], v [h·w]; pixel centres at integers) of the centres of a feature
    map's cells at `stride`, row-major: cell (i, j) covers pixels [j·s, (j+1)·s) × [i·s, (i+1)·s)."""
    h, w = cells_hw
    v, u = np.meshgrid((np.arange(h) + 0.5) * stride - 0.5, (np.arange(w) + 0.5) * stride - 0.5, indexing="ij")
    return u.reshape(-1), v.reshape(-1)


def first_hit(semantics: np.ndarray, grid: EgoGrid, ego_to_pixel: np.ndarray, cells_hw: tuple[int, int],
              stride: int, depth_max: float, step: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Along the ray of each cell centre of a stride-`stride` map of `cells_hw` (h, w): the camera
    z-depth float32 [h, w] of the first voxel of `semantics` uint8 [X, Y, Z] (on `grid`) that is
    not free, inf where there is none closer than `depth_max`, and that voxel's class uint8 [h, w]
    (FREE where none). ego_to_pixel [4, 4] = pad(K) · cam_from_ego. The ray is marched in steps of
    `step` m of camera z (default: a quarter of the smallest voxel side), so the depth is the
    first sample inside the voxel, at most one step (times the ray's slope) past its face."""
    step = 0.25 * min(grid.voxel_size) if step is None else step
    inv = np.linalg.inv(np.asarray(ego_to_pixel, np.float64))  # ego = inv · (u·z, v·z, z, 1)
    u, v = cell_centres(cells_hw, stride)
    dirs = (inv[:3, :3] @ np.stack([u, v, np.ones_like(u)])).T  # [R, 3] ego metres per metre of z
    origin = inv[:3, 3]
    t = np.arange(step, depth_max, step)  # [T] camera z of the samples
    depth = np.full(len(u), np.inf, np.float32)
    cls = np.full(len(u), FREE, np.uint8)
    for r0 in range(0, len(u), RAYS_PER_CHUNK):
        d = dirs[r0:r0 + RAYS_PER_CHUNK]
        idx, inside = grid.index_of(origin + t[None, :, None] * d[:, None, :])  # [r, T, 3], [r, T]
        idx = np.where(inside[..., None], idx, 0)
        label = semantics[idx[..., 0], idx[..., 1], idx[..., 2]]  # [r, T]
        occupied = inside & (label != FREE)
        hit = occupied.any(1)
        first = occupied.argmax(1)
        rows = np.nonzero(hit)[0]
        depth[r0 + rows] = t[first[rows]]
        cls[r0 + rows] = label[rows, first[rows]]
    h, w = cells_hw
    return depth.reshape(h, w), cls.reshape(h, w)


def feature_cells(image_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """(h, w) of the cells of a stride-`stride` map of a (W, H) image: the ResNet's padded strided
    convolutions round each halving up."""
    W, H = image_size
    h, w = H, W
    for _ in range(int(np.log2(stride))):
        h, w = -(-h // 2), -(-w // 2)
    return h, w
