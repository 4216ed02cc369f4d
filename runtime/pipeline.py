"""A whole swarm's prediction on one machine with the exported graphs: every UAV encodes and masks,
every ego receives its peers' selections and fuses. The daemons do the same across processes
(service/); this in-process chain is what the export verifies against PyTorch and what a daemon's
answer is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bev_warp import src_from_dst
from .collab import aggregate, select
from .engine import Engine


@dataclass(frozen=True)
class UavState:
    """What one UAV has after encoding a frame: kept on board (occ_feat) or offered to peers."""

    occ_feat: np.ndarray  # [C, Z', Y', X']
    bev_feat: np.ndarray  # [C_bev, Y', X']
    quality: np.ndarray  # [Y', X']
    support: np.ndarray  # bool [Y', X']
    request: np.ndarray  # bool [Y', X']
    world_from_ego: np.ndarray  # [4, 4]


def encode_uav(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
               altitude: float) -> UavState:
    enc = engine.encode(images, ego_to_pixel)
    m = engine.mask(enc["bev_feat"], altitude)
    return UavState(enc["occ_feat"], enc["bev_feat"], m["quality"], m["support"], m["request"],
                    np.asarray(world_from_ego, dtype=np.float64))


def receive(engine: Engine, ego: UavState, peers: list[UavState],
            mode: str | None = None) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The ego's aggregated received features [C_bev, Y', X'], their mask [Y', X'] and each peer's
    transmitted cells (bool [Y', X'])."""
    geom = engine.manifest.bev
    mode = mode or engine.manifest.quality.mode
    feats, cells = [], []
    for p in peers:
        f, c = select(p.bev_feat, p.support, ego.request, geom, src_from_dst(ego.world_from_ego, p.world_from_ego),
                      mode)
        feats.append(f)
        cells.append(c)
    received, mask = aggregate(feats, cells, ego.bev_feat.shape)
    return received, mask, cells


def predict_swarm(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
                  altitude: np.ndarray, collaborate: bool = True, mode: str | None = None,
                  outputs: tuple[str, ...] = ("labels", "confidence")) -> list[dict[str, np.ndarray]]:
    """images [K, N, H, W, 3], ego_to_pixel [K, N, 4, 4], world_from_ego [K, 4, 4], altitude [K] →
    per UAV the fusion outputs plus `cells` [K-1, Y', X'] (what each peer sent it)."""
    K = images.shape[0]
    states = [encode_uav(engine, images[k], ego_to_pixel[k], world_from_ego[k], float(altitude[k])) for k in range(K)]
    results = []
    for k, ego in enumerate(states):
        peers = [s for j, s in enumerate(states) if j != k] if collaborate else []
        received, mask, cells = receive(engine, ego, peers, mode)
        out = engine.fuse(ego.occ_feat, received, mask, outputs)
        out["cells"] = np.array(cells, dtype=bool).reshape((len(cells),) + engine.manifest.bev.shape)
        results.append(out)
    return results
