"""DMPG, Dual-Mask Perceptual Guidance: a quality score per BEV cell, the support mask (cells a UAV
can offer) and the request mask (cells it asks for), and the selection of what a peer transmits.

    quality = α · h / √(h² + d²) + β · |G| / ε

h is the UAV's altitude, d the horizontal distance from the UAV to the cell. G is the perceptual
map computed from F_bev by the paper's "two 2D convolutions"; this project makes it a learned
confidence (sigmoid, so |G| / ε with ε = 1 lies in [0, 1]) trained to predict which cells the UAV's
cameras observe — a cell a camera never saw is worth nothing to a peer however close it is.
support = quality > ξ, request = not support; a peer sends (M_req ∩ τ M_sup) ⊙ τ F_bev.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mcop_edge.runtime.bev_warp import BevGeometry

from . import bev_warp


@dataclass(frozen=True)
class DMPGConfig:
    alpha: float = 0.5  # weight of the viewing-geometry term
    beta: float = 0.5  # weight of the perceptual term
    epsilon: float = 1.0  # normaliser of |G|
    threshold: float = 0.8  # ξ
    mode: str = "dmpg"  # "dmpg", or "full": every cell of the peer's grid is sent


class DMPG(nn.Module):
    def __init__(self, bev_channels: int, geom: BevGeometry, cfg: DMPGConfig = DMPGConfig(), hidden: int = 16) -> None:
        super().__init__()
        if cfg.mode not in ("dmpg", "full"):
            raise ValueError(f"unknown DMPG mode {cfg.mode!r}; choose 'dmpg' or 'full'")
        if cfg.epsilon <= 0:
            raise ValueError(f"DMPG epsilon must be positive, got {cfg.epsilon}")
        self.cfg, self.geom = cfg, geom
        self.conv1 = nn.Conv2d(bev_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, 1, 3, padding=1)
        (Y, X), (dy, dx), (y0, x0) = geom.shape, geom.cell, geom.lower
        ys = y0 + (torch.arange(Y) + 0.5) * dy
        xs = x0 + (torch.arange(X) + 0.5) * dx
        d2 = ys[:, None] ** 2 + xs[None, :] ** 2  # squared horizontal distance to the UAV [Y, X]
        self.register_buffer("distance2", d2, persistent=False)

    def perception_logits(self, bev: torch.Tensor) -> torch.Tensor:
        """G before the sigmoid [B, Y, X] (trained with BCE on the cells the cameras observe)."""
        return self.conv2(torch.relu(self.conv1(bev)))[:, 0]

    def forward(self, bev: torch.Tensor, altitude: torch.Tensor) -> dict[str, torch.Tensor]:
        """bev [B, C, Y, X], altitude [B] metres → quality [B, Y, X] and the support / request masks."""
        g_logits = self.perception_logits(bev)
        h = altitude.to(bev.dtype)[:, None, None]
        geometric = h / torch.sqrt(h**2 + self.distance2)
        quality = self.cfg.alpha * geometric + self.cfg.beta * torch.sigmoid(g_logits) / self.cfg.epsilon
        support = quality > self.cfg.threshold
        return {"quality": quality, "support": support, "request": ~support, "perception_logits": g_logits}

    def select(self, peer_bev: torch.Tensor, peer_support: torch.Tensor, ego_request: torch.Tensor,
               src_from_dst_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What one peer transmits, in the ego grid: (features [B, C, Y, X], cell mask [B, Y, X]).
        peer_bev [B, C, Y, X] and peer_support [B, Y, X] in the peer's grid; ego_request [B, Y, X];
        src_from_dst_xy [B, 3, 3] maps ego (x, y) to peer (x, y)."""
        ones = torch.ones_like(peer_support, dtype=peer_bev.dtype)
        inside = bev_warp.warp_mask(ones, self.geom, src_from_dst_xy) > 0.5  # cells the peer's grid covers
        if self.cfg.mode == "full":
            cells = inside
        else:
            cells = inside & ego_request & (bev_warp.warp_mask(peer_support, self.geom, src_from_dst_xy) > 0.5)
        feats = bev_warp.warp_features(peer_bev, self.geom, src_from_dst_xy) * cells[:, None].to(peer_bev.dtype)
        return feats, cells
