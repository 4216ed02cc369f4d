"""Ground truth in the ego grid: semantics by voxel-exact sampling of the scene, and visibility by
ray casting (Occ3D's `mask_camera`, and `mask_swarm` for the union over the swarm's cameras).

A voxel is observed by a camera when the ray through the pixel nearest to the voxel centre's
projection enters the voxel before it hits a surface: free voxels in front of the first surface and
the voxel holding the surface are observed, everything behind it or outside the image is not.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import FREE
from mcop_edge.runtime.grid import EgoGrid

from . import materials as M
from .raycast import ego_semantics, observe_voxels
from .town import Volume


@dataclass(frozen=True)
class DepthView:
    """What one camera saw: its pose and per-pixel distance to the first surface."""

    world_from_cam: np.ndarray  # [4, 4]
    K: np.ndarray  # [3, 3]
    depth: np.ndarray  # float64 [H, W], inf where the ray met nothing


def semantics(vol: Volume, grid: EgoGrid, world_from_ego: np.ndarray) -> np.ndarray:
    """Labels uint8 [X, Y, Z] of the ego grid placed at `world_from_ego` [4, 4]."""
    sub = int(max(2, np.ceil(max(grid.voxel_size) / vol.res)))
    out = np.empty(grid.shape, np.uint8)
    ego_semantics(vol.mat, M.MATERIAL_CLASS, vol.lower, float(vol.res), np.ascontiguousarray(world_from_ego),
                  np.asarray(grid.shape, np.int64), np.asarray(grid.voxel_size, np.float64), grid.lower, sub, FREE,
                  out)
    return out


@lru_cache(maxsize=4)
def _centres(grid: EgoGrid) -> np.ndarray:
    """Voxel centres [V, 3] of a grid, computed once (observed() runs twice per UAV and frame)."""
    c = np.ascontiguousarray(grid.centers().reshape(-1, 3))
    c.setflags(write=False)
    return c


def observed(grid: EgoGrid, world_from_ego: np.ndarray, views: list[DepthView],
             already: np.ndarray | None = None) -> np.ndarray:
    """bool [X, Y, Z]: voxels of the grid at `world_from_ego` that any of `views` observes, or that
    `already` [X, Y, Z] marks as observed (those are not tested again)."""
    centres = _centres(grid)  # ego [V, 3]
    half = np.asarray(grid.voxel_size, np.float64) / 2.0
    seen = np.zeros(centres.shape[0], bool) if already is None else already.reshape(-1).copy()
    for view in views:
        cam_from_ego = G.invert_rigid(view.world_from_cam) @ world_from_ego
        observe_voxels(centres, half, cam_from_ego, view.K, np.linalg.inv(view.K), view.depth, seen)
    return seen.reshape(grid.shape)
