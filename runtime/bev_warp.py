"""The warp τ of a peer's BEV map into the ego's BEV grid (numpy; the training side computes the
same with torch `grid_sample`, models/network/bev_warp.py, and a test holds them equal).

BEV maps are [C, Y, X]: row = y index (left), column = x index (forward), cell (iy, ix) centred at
x = x_min + (ix + 0.5)·dx, y = y_min + (iy + 0.5)·dy of its UAV's ego frame. Features are sampled
bilinearly between cell centres (zeros outside the peer's grid); masks take the nearest cell, floor(x + 0.5)
in both paths, so a sample exactly half-way between two cells takes the upper one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BevGeometry:
    """A UAV-centred BEV grid: `shape` (Y, X) cells of `cell` (dy, dx) metres around the ego origin."""

    shape: tuple[int, int]  # (Y, X)
    cell: tuple[float, float]  # (dy, dx) metres

    @property
    def lower(self) -> tuple[float, float]:
        """(y_min, x_min) in the ego frame."""
        return (-self.shape[0] * self.cell[0] / 2.0, -self.shape[1] * self.cell[1] / 2.0)

    def centres(self) -> np.ndarray:
        """Ego (x, y) of every cell centre, float64 [Y, X, 2]."""
        (Y, X), (dy, dx), (y0, x0) = self.shape, self.cell, self.lower
        ys = y0 + (np.arange(Y) + 0.5) * dy
        xs = x0 + (np.arange(X) + 0.5) * dx
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        return np.stack([xx, yy], -1)


def src_from_dst(world_from_ego_dst: np.ndarray, world_from_ego_src: np.ndarray) -> np.ndarray:
    """2-D affine [3, 3] taking ego (x, y) of the receiving UAV to ego (x, y) of the sending one
    (both ego frames are level, so the planar part of the 4×4 poses is exact)."""
    T = np.linalg.inv(world_from_ego_src) @ world_from_ego_dst
    A = np.eye(3)
    A[:2, :2] = T[:2, :2]
    A[:2, 2] = T[:2, 3]
    return A


def source_pixels(geom: BevGeometry, src_from_dst_xy: np.ndarray) -> np.ndarray:
    """Fractional (column, row) [Y, X, 2] in the sender's grid of each receiver cell centre."""
    c = geom.centres()  # [Y, X, 2] receiver ego (x, y)
    p = c @ src_from_dst_xy[:2, :2].T + src_from_dst_xy[:2, 2]  # sender ego (x, y)
    (dy, dx), (y0, x0) = geom.cell, geom.lower
    return np.stack([(p[..., 0] - x0) / dx - 0.5, (p[..., 1] - y0) / dy - 0.5], -1)


def warp_features(src: np.ndarray, geom: BevGeometry, src_from_dst_xy: np.ndarray) -> np.ndarray:
    """Bilinear warp of the sender's features src [C, Y, X] into the receiver's grid; zeros where
    the sample falls outside (each of the four neighbours outside counts as zero)."""
    C, Y, X = src.shape
    pix = source_pixels(geom, src_from_dst_xy)
    u, v = pix[..., 0], pix[..., 1]
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    out = np.zeros((C, Y, X), dtype=np.float64)
    for dv in (0, 1):
        for du in (0, 1):
            uu, vv = u0 + du, v0 + dv
            w = (1.0 - np.abs(u - uu)) * (1.0 - np.abs(v - vv))
            ok = (uu >= 0) & (uu < X) & (vv >= 0) & (vv < Y)
            out += np.where(ok, w, 0.0)[None] * src[:, np.clip(vv, 0, Y - 1), np.clip(uu, 0, X - 1)]
    return out.astype(src.dtype)


def warp_mask(src: np.ndarray, geom: BevGeometry, src_from_dst_xy: np.ndarray) -> np.ndarray:
    """Nearest-cell warp of a bool mask src [Y, X] into the receiver's grid (False outside)."""
    Y, X = src.shape
    pix = source_pixels(geom, src_from_dst_xy)
    uu, vv = np.floor(pix[..., 0] + 0.5).astype(np.int64), np.floor(pix[..., 1] + 0.5).astype(np.int64)
    ok = (uu >= 0) & (uu < X) & (vv >= 0) & (vv < Y)
    return ok & src[np.clip(vv, 0, Y - 1), np.clip(uu, 0, X - 1)]
