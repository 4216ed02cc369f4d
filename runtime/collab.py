"""Collaboration maths on the UAV (numpy): what a peer sends, (M_req ∩ τM_sup) ⊙ τF_bev, and how
the receiver aggregates several peers. The same rules as the training code (models/network/dmpg.py
`DMPG.select` and models/network/cafi.py `aggregate`); a test holds them equal.
"""

from __future__ import annotations

import numpy as np

from .bev_warp import BevGeometry, warp_features, warp_mask
from .blob_size import blob_bytes, cells_within

SELECTION_MODES = ("dmpg", "full")


def select(peer_bev: np.ndarray, peer_support: np.ndarray, ego_request: np.ndarray, geom: BevGeometry,
           src_from_dst_xy: np.ndarray, mode: str = "dmpg") -> tuple[np.ndarray, np.ndarray]:
    """What one peer transmits, in the ego grid: (features float32 [C, Y, X], cells bool [Y, X]).
    peer_bev [C, Y, X] and peer_support bool [Y, X] live in the peer's grid, ego_request bool [Y, X]
    in the ego's; src_from_dst_xy [3, 3] maps ego (x, y) to peer (x, y). `full` sends every cell
    the peer's grid covers."""
    if mode not in SELECTION_MODES:
        raise ValueError(f"unknown selection mode {mode!r}; choose one of {SELECTION_MODES}")
    if peer_bev.ndim != 3 or peer_bev.shape[1:] != geom.shape:
        raise ValueError(f"peer_bev must be [C, {geom.shape[0]}, {geom.shape[1]}], got {list(peer_bev.shape)}")
    for name, m in (("peer_support", peer_support), ("ego_request", ego_request)):
        if m.shape != geom.shape:
            raise ValueError(f"{name} must be {list(geom.shape)}, got {list(m.shape)}")
    cells = warp_mask(np.ones(geom.shape, dtype=bool), geom, src_from_dst_xy)  # cells the peer's grid covers
    if mode == "dmpg":
        cells &= ego_request.astype(bool) & warp_mask(peer_support.astype(bool), geom, src_from_dst_xy)
    feats = warp_features(peer_bev.astype(np.float32), geom, src_from_dst_xy) * cells[None]
    return feats.astype(np.float32), cells


def aggregate(features: list[np.ndarray], masks: list[np.ndarray],
              shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Masked mean of the peers' features [C, Y, X] (zero outside their cells) with cell masks
    [Y, X]: each cell averages the peers that sent it, zero where none did. `shape` (C, Y, X) is the
    result's shape when no peer sent anything. Returns (received float32 [C, Y, X], mask bool [Y, X])."""
    if len(features) != len(masks):
        raise ValueError(f"{len(features)} feature maps but {len(masks)} masks")
    if not features:
        return np.zeros(shape, dtype=np.float32), np.zeros(shape[1:], dtype=bool)
    count = np.sum([m.astype(np.float32) for m in masks], axis=0)  # [Y, X]
    total = np.sum([f.astype(np.float32) for f in features], axis=0)  # [C, Y, X]
    return (total / np.maximum(count, 1.0)[None]).astype(np.float32), count > 0


def apply_budget(cells: np.ndarray, quality: np.ndarray, channels: int, budget: int | None,
                 dtype: str = "fp16") -> np.ndarray:
    """The cells to send under a byte budget: all of `cells` when their blob fits, else the
    highest-`quality` ones (quality [Y, X] in the same grid) as long as the blob stays within it."""
    if budget is None:
        return cells
    n, grid = int(cells.sum()), cells.size
    if blob_bytes(n, channels, grid, dtype) <= budget:
        return cells
    index = np.flatnonzero(cells)
    keep = index[np.argsort(-quality.reshape(-1)[index], kind="stable")[:cells_within(budget, channels, grid, dtype)]]
    out = np.zeros(grid, dtype=bool)
    out[keep] = True
    return out.reshape(cells.shape)
