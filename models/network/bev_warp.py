"""The warp τ in torch: differentiable bilinear sampling of a peer's BEV features in the ego grid,
the same maths as `runtime.bev_warp` (a test holds the two equal). Masks take the nearest cell with
the runtime's rule, floor(x + 0.5), so a sample exactly half-way between two cells takes the upper
one in both paths (grid_sample's nearest mode rounds half to even)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from mcop_edge.runtime.bev_warp import BevGeometry

from .autocast import float32


def source_pixels(geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """Fractional (column, row) [B, Y, X, 2] in the sender's grid of each receiver cell centre,
    from 2-D affines src_from_dst_xy [B, 3, 3] (receiver ego xy → sender ego xy)."""
    (Y, X), (dy, dx), (y0, x0) = geom.shape, geom.cell, geom.lower
    dtype, device = src_from_dst_xy.dtype, src_from_dst_xy.device
    ys = y0 + (torch.arange(Y, dtype=dtype, device=device) + 0.5) * dy
    xs = x0 + (torch.arange(X, dtype=dtype, device=device) + 0.5) * dx
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    c = torch.stack([xx, yy], -1).view(1, Y * X, 2)  # receiver ego (x, y)
    with float32(device):  # metres to a cell's fraction: never in bfloat16
        p = c @ src_from_dst_xy[:, :2, :2].transpose(1, 2) + src_from_dst_xy[:, None, :2, 2]  # [B, Y·X, 2]
    col = (p[..., 0] - x0) / dx - 0.5
    row = (p[..., 1] - y0) / dy - 0.5
    return torch.stack([col, row], -1).view(-1, Y, X, 2)


def sampling_grid(geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """grid_sample grid [B, Y, X, 2] (align_corners=False) of each receiver cell in the sender's map."""
    Y, X = geom.shape
    pix = source_pixels(geom, src_from_dst_xy)  # fractional pixel → grid_sample's [-1, 1]
    return torch.stack([(2 * pix[..., 0] + 1) / X - 1, (2 * pix[..., 1] + 1) / Y - 1], -1)


def warp_features(src: torch.Tensor, geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """src [B, C, Y, X] → the same features in the receiver's grid, bilinear, zeros outside (in
    float32 when `src` is bfloat16 from autocast, so the sampling positions stay exact)."""
    grid = sampling_grid(geom, src_from_dst_xy)
    if src.dtype == torch.bfloat16:
        src = src.float()
    return F.grid_sample(src, grid.to(src.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)


def warp_mask(src: torch.Tensor, geom: BevGeometry, src_from_dst_xy: torch.Tensor) -> torch.Tensor:
    """src [B, Y, X] (0/1) → nearest-cell warp into the receiver's grid, 0 outside."""
    Y, X = geom.shape
    nearest = torch.floor(source_pixels(geom, src_from_dst_xy) + 0.5).long()  # [B, Y, X, 2]
    u, v = nearest[..., 0], nearest[..., 1]
    inside = (u >= 0) & (u < X) & (v >= 0) & (v < Y)
    index = (v.clamp(0, Y - 1) * X + u.clamp(0, X - 1)).flatten(1)  # [B, Y·X]
    picked = src.flatten(1).gather(1, index).view(src.shape)
    return picked * inside.to(picked.dtype)
