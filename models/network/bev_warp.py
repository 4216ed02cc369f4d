"""The warp τ in torch: differentiable bilinear sampling of a peer's BEV features in the ego grid,
the same maths as `runtime.bev_warp` (a test holds the two equal)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mcop_edge.runtime.bev_warp import BevGeometry


def sampling_grid(geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """grid_sample grid [B, Y, X, 2] (align_corners=False) of each receiver cell in the sender's
    map, from 2-D affines src_from_dst_xy [B, 3, 3] (receiver ego xy → sender ego xy)."""
    (Y, X), (dy, dx), (y0, x0) = geom.shape, geom.cell, geom.lower
    dtype, device = src_from_dst_xy.dtype, src_from_dst_xy.device
    ys = y0 + (torch.arange(Y, dtype=dtype, device=device) + 0.5) * dy
    xs = x0 + (torch.arange(X, dtype=dtype, device=device) + 0.5) * dx
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    c = torch.stack([xx, yy], -1).view(1, Y * X, 2)  # receiver ego (x, y)
    p = c @ src_from_dst_xy[:, :2, :2].transpose(1, 2) + src_from_dst_xy[:, None, :2, 2]  # [B, Y·X, 2]
    # metric → fractional pixel (column, row) → grid_sample's [-1, 1] with align_corners=False
    col = (p[..., 0] - x0) / dx - 0.5
    row = (p[..., 1] - y0) / dy - 0.5
    grid = torch.stack([(2 * col + 1) / X - 1, (2 * row + 1) / Y - 1], -1)
    return grid.view(-1, Y, X, 2)


def warp_features(src: torch.Tensor, geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """src [B, C, Y, X] → the same features in the receiver's grid, bilinear, zeros outside."""
    grid = sampling_grid(geom, src_from_dst_xy).to(src.dtype)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def warp_mask(src: torch.Tensor, geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """src [B, Y, X] (0/1) → nearest-cell warp into the receiver's grid, 0 outside."""
    grid = sampling_grid(geom, src_from_dst_xy)
    return F.grid_sample(src[:, None].to(grid.dtype), grid, mode="nearest", padding_mode="zeros",
                         align_corners=False)[:, 0]
