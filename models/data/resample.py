"""Labels from one ego grid on another (a dataset's 0.4 m labels on the tiny model's 1.5625 m grid):
the rule of the synthetic generator, applied to label voxels instead of scene voxels."""

from __future__ import annotations

import numpy as np

from mcop_edge.runtime.classes import FREE
from mcop_edge.runtime.grid import EgoGrid


def _sample_index(src: EgoGrid, dst: EgoGrid, axis: int) -> tuple[np.ndarray, int]:
    """Source cell [n_dst, s] under `s` evenly spaced sample points of each destination cell along
    `axis` (s = ⌈dst cell / src cell⌉, at least 1); the padding index src.shape[axis] where outside."""
    n_dst, d = dst.shape[axis], dst.voxel_size[axis]
    s = max(1, int(np.ceil(d / src.voxel_size[axis] - 1e-9)))
    pos = dst.lower[axis] + (np.arange(n_dst)[:, None] + (np.arange(s)[None, :] + 0.5) / s) * d
    idx = np.floor((pos - src.lower[axis]) / src.voxel_size[axis] + 1e-9).astype(np.int64)
    idx[(idx < 0) | (idx >= src.shape[axis])] = src.shape[axis]
    return idx, s


def resample_labels(semantics: np.ndarray, masks: dict[str, np.ndarray], src: EgoGrid,
                    dst: EgoGrid) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """semantics uint8 [X, Y, Z] and bool masks [X, Y, Z] on `src` → the same on `dst`.
    A destination voxel is sampled at s_x·s_y·s_z points: free when every sample is free (or outside
    the source grid), else the most frequent occupied class among them (ties to the lower id); a
    mask is set when any sample is set."""
    if semantics.shape != src.shape:
        raise ValueError(f"semantics has shape {semantics.shape}, the source grid is {src.shape}")
    (ix, sx), (iy, sy), (iz, sz) = (_sample_index(src, dst, a) for a in range(3))
    X, Y, Z = dst.shape
    sel = (ix[:, :, None, None, None, None], iy[None, None, :, :, None, None], iz[None, None, None, None, :, :])

    sem = np.pad(semantics, ((0, 1), (0, 1), (0, 1)), constant_values=FREE)[sel]  # [X, sx, Y, sy, Z, sz]
    counts = np.stack([(sem == c).sum(axis=(1, 3, 5)) for c in range(FREE)], axis=-1)  # [X, Y, Z, FREE]
    out = np.where(counts.any(-1), counts.argmax(-1), FREE).astype(np.uint8)
    out_masks = {name: np.pad(m.astype(bool), ((0, 1), (0, 1), (0, 1)))[sel].any(axis=(1, 3, 5))
                 for name, m in masks.items()}
    assert out.shape == (X, Y, Z)
    return out, out_masks
