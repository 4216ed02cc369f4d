"""Where a model's errors lie (`mcop-edge eval --errors`), for one UAV alone inside its
`mask_camera`, and alone and with its peers inside `mask_swarm`: per class, how far its false
positives are from the nearest true voxel of the class, how many of them sit on a camera ray in
front of one (the smear towards the camera), and precision and recall per height level. IoU says
how much is wrong; this says where."""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES, SEMANTIC_IDS
from mcop_edge.runtime.geometry import invert_rigid
from mcop_edge.runtime.grid import EgoGrid

NEAR = (1, 3, 7)  # Chebyshev distances (voxels) the false positives are counted within
RAY_REACH = NEAR[-1]  # how far behind a false positive (voxels, along its ray) a true voxel is looked for


def dilate(mask: np.ndarray) -> np.ndarray:
    """mask bool [X, Y, Z] grown by one voxel along every axis and diagonal (a 3 × 3 × 3 cube)."""
    out = mask.copy()
    for axis in range(3):
        grown = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def distance_to(mask: np.ndarray, limit: int) -> np.ndarray:
    """Chebyshev distance int16 [X, Y, Z] from each voxel to the nearest True voxel of `mask` [X, Y, Z]:
    0 on the mask, limit + 1 beyond `limit` or where the mask has none."""
    d = np.where(mask, 0, limit + 1).astype(np.int16)
    reach = mask
    for r in range(1, limit + 1):
        grown = dilate(reach)
        d[grown & ~reach] = r
        reach = grown
    return d


def camera_centres(cam_from_ego: np.ndarray, world_from_ego: np.ndarray, ego: int, uavs: list[int]) -> np.ndarray:
    """The centres of the cameras of `uavs` in the ego frame of UAV `ego` (metres [len(uavs) · N, 3]),
    from one frame's cam_from_ego [K, N, 4, 4] and world_from_ego [K, 4, 4]."""
    ego_from_world = invert_rigid(world_from_ego[ego])
    return np.array([(ego_from_world @ world_from_ego[j] @ invert_rigid(T))[:3, 3]
                     for j in uavs for T in cam_from_ego[j]])


def in_front_of(voxels: np.ndarray, target: np.ndarray, camera: np.ndarray, grid: EgoGrid,
                reach: int = RAY_REACH) -> np.ndarray:
    """bool [N]: whether the ray from `camera` (ego metres [3]) through each voxel centre (indices
    int [N, 3]) meets a voxel of `target` bool [X, Y, Z] within `reach` voxels behind it."""
    if len(voxels) == 0:
        return np.zeros(0, bool)
    step = 0.5 * min(grid.voxel_size)
    centres = grid.centers()[tuple(voxels.T)]  # [N, 3] ego metres
    direction = centres - camera
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-9)
    hit = np.zeros(len(voxels), bool)
    for t in np.arange(1, int(np.ceil(reach * max(grid.voxel_size) / step)) + 1) * step:
        idx, inside = grid.index_of(centres + t * direction)  # [N, 3], [N]
        own = np.all(idx == voxels, axis=1)  # still inside the false positive's own voxel
        ok = inside & ~own
        hit[ok] |= target[tuple(idx[ok].T)]
    return hit


class ErrorStructure:
    """Accumulates over UAV-frames; `summary()` gives the shares (docs/MODEL.md, "Where the errors lie")."""

    def __init__(self, depth: int):
        C = len(SEMANTIC_IDS)
        self.false_positives = np.zeros(C, np.int64)  # [C]
        self.within = np.zeros((C, len(NEAR)), np.int64)  # [C, len(NEAR)] false positives within NEAR[i]
        self.on_ray = np.zeros(C, np.int64)  # [C] false positives in front of a true voxel on their ray
        self.per_height = np.zeros((C, 3, depth), np.int64)  # [C, (predicted, true, both), Z]

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, cameras: np.ndarray, grid: EgoGrid) -> None:
        """One UAV: labels uint8 [X, Y, Z] predicted and true, the mask scored in (mask_camera or
        mask_swarm, bool [X, Y, Z]), and the centres of the cameras that see it in its ego frame (metres
        [N, 3]; a voxel is on a ray when it is on any camera's). The distances look at every true voxel,
        masked or not."""
        for c in SEMANTIC_IDS:
            true = gt == c  # every true voxel of the class, masked or not
            p, g = (pred == c) & mask, true & mask
            self.per_height[c] += np.stack([p.sum((0, 1)), g.sum((0, 1)), (p & g).sum((0, 1))])
            fp = p & ~true
            n = int(fp.sum())
            if not n:
                continue
            self.false_positives[c] += n
            d = distance_to(true, NEAR[-1])[fp]
            self.within[c] += [(d <= r).sum() for r in NEAR]
            voxels = np.argwhere(fp)  # [n, 3]
            self.on_ray[c] += int(np.any([in_front_of(voxels, true, cam, grid) for cam in cameras], axis=0).sum())

    def summary(self) -> dict:
        def share(a, b):
            return None if b == 0 else round(float(a) / float(b), 4)

        out = {}
        for c in SEMANTIC_IDS:
            n = int(self.false_positives[c])
            predicted, true, both = self.per_height[c]
            out[CLASS_NAMES[c]] = {
                "false_positives": n,
                **{f"within_{r}": share(self.within[c, i], n) for i, r in enumerate(NEAR)},
                "in_front_on_ray": share(self.on_ray[c], n),
                "precision_per_height": [share(b, p) for b, p in zip(both, predicted)],
                "recall_per_height": [share(b, t) for b, t in zip(both, true)],
            }
        return out
