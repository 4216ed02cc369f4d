"""Which part of the swarm's view a UAV's voxels lie in (`mcop-edge eval --errors`), and how well each
part is predicted alone and with peers. Inside `mask_swarm` a voxel is:

- `own_view`: in the UAV's own `mask_camera`;
- `peers_delivered`: seen only by peers, and its pillar reached the ego from at least one of them;
- `peers_unsupported`: seen only by peers, the ego requested its pillar, and no peer sent it (no
  peer's grid covers it, or no peer's quality passed ξ there);
- `peers_unrequested`: seen only by peers, and the ego did not request its pillar (its own quality
  passed ξ there).

The delivery is what the collaborating setting's exchange transmitted (`MCOP.exchange`: in
`mcop-edge eval`, its DMPG selection, with no byte budget). It says how much of a class's
with-peers figure is capped by what peers offer at ξ, rather than by how well what arrives is
fused (docs/MODEL.md, "Where the errors lie")."""

from __future__ import annotations

import numpy as np
import torch

from mcop_edge.runtime.classes import CLASS_NAMES, SEMANTIC_IDS
from mcop_edge.runtime.miou import OccupancyMetrics

REGIONS = ("own_view", "peers_delivered", "peers_unsupported", "peers_unrequested")
OUTSIDE = -1  # a voxel outside mask_swarm


def pillar_delivery(exchanged: dict[str, torch.Tensor], K: int) -> tuple[np.ndarray, np.ndarray]:
    """`MCOP.exchange`'s outputs for one swarm of K UAVs (batch 1) → (requested, delivered), bool
    [K, Y', X'] each, in each ego's grid: the pillars the ego asks for (not its own support), and
    those at least one of its peers sent it."""
    requested = ~exchanged["support"][0].numpy()  # [K, Y', X']
    sent = exchanged["transmitted_cells"][0].numpy()  # [K·(K-1), Y', X'], ego-major (none alone)
    return requested, sent.reshape(K, K - 1, *sent.shape[1:]).any(1)


def voxel_regions(mask_camera: np.ndarray, mask_swarm: np.ndarray, requested: np.ndarray, delivered: np.ndarray,
                  downsample: tuple[int, int, int]) -> np.ndarray:
    """One UAV: masks bool [X, Y, Z] and its pillars' requested / delivered bool [Y', X'] (the query
    grid, `downsample` = (sx, sy, sz) voxels per cell) → int8 [X, Y, Z], the index in REGIONS of each
    voxel's region, OUTSIDE beyond mask_swarm."""
    sx, sy = downsample[0], downsample[1]

    def per_voxel(pillars: np.ndarray) -> np.ndarray:  # [Y', X'] → [X, Y, 1]
        return np.repeat(np.repeat(pillars, sy, 0), sx, 1).T[:, :, None]

    req, got = per_voxel(requested), per_voxel(delivered)
    own, swarm = mask_camera.astype(bool), mask_swarm.astype(bool)
    out = np.full(mask_swarm.shape, OUTSIDE, np.int8)
    peers = swarm & ~own
    out[peers & ~req] = REGIONS.index("peers_unrequested")
    out[peers & req & ~got] = REGIONS.index("peers_unsupported")
    out[peers & got] = REGIONS.index("peers_delivered")
    out[swarm & own] = REGIONS.index("own_view")
    return out


class RegionMetrics:
    """Occupancy metrics per region of `voxel_regions`, accumulated over UAV-frames, with each class's
    share of its true voxels (inside mask_swarm) that lies in each region."""

    def __init__(self) -> None:
        self.metrics = [OccupancyMetrics() for _ in REGIONS]

    def update(self, pred: np.ndarray, gt: np.ndarray, regions: np.ndarray) -> None:
        """One UAV: labels uint8 [X, Y, Z] predicted and true, regions int8 [X, Y, Z]."""
        for r, m in enumerate(self.metrics):
            m.update(pred, gt, regions == r)

    def summary(self) -> dict:
        true = np.stack([m.cm.sum(1) for m in self.metrics])  # [region, class] true voxels
        total = true.sum(0)  # [class]

        def share(r: int, c: int) -> float | None:
            return None if total[c] == 0 else round(float(true[r, c] / total[c]), 4)

        return {name: {"share_of_true": {CLASS_NAMES[c]: share(r, c) for c in SEMANTIC_IDS},
                       **self.metrics[r].summary()}
                for r, name in enumerate(REGIONS)}
