"""AAR, Altitude-Aware Reduction: F_occ [B, C, Z, Y, X] → the transmitted BEV F_bev [B, C_bev, Y, X].

An auxiliary per-voxel occupancy logit gives the valid mask M_z = sigmoid(logit) > θ; the altitude
map A is the mean altitude index (1..Z) of the valid voxels of each pillar divided by Z (0 where no
voxel is valid); F_bev = Ψ( (1/Z) Σ_z M_z ⊙ F_occ ‖ A ) with Ψ a 3×3 conv. Ablation modes of the
paper's Table (compression without DMPG): `avg` (plain z-average, no mask, no A), `conv` (a 3-D
conv collapsing z), `none` (transmit F_occ itself, z folded into channels).

The threshold has no gradient, so the occupancy logit learns from its BCE loss alone. With
`straight_through` the training backward treats M_z as its probability, so the segmentation loss
also shapes which voxels count; the forward (and so inference and the export) is unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

COMPRESS_MODES = ("aar", "avg", "conv", "none")


class AAR(nn.Module):
    def __init__(self, embed_dims: int, z_cells: int, bev_channels: int = 8, mode: str = "aar",
                 threshold: float = 0.5, straight_through: bool = False) -> None:
        super().__init__()
        if mode not in COMPRESS_MODES:
            raise ValueError(f"unknown compress mode {mode!r}; choose one of {COMPRESS_MODES}")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"AAR threshold must be in (0, 1), got {threshold}")
        self.mode, self.threshold, self.z_cells = mode, threshold, z_cells
        self.straight_through = straight_through
        self.occupancy = nn.Conv3d(embed_dims, 1, 1)  # auxiliary occupancy logit per voxel
        if mode == "none":
            self.out_channels = embed_dims * z_cells
            self.psi = nn.Identity()
        else:
            in_ch = embed_dims + (1 if mode == "aar" else 0)
            self.collapse = nn.Conv3d(embed_dims, embed_dims, (z_cells, 1, 1)) if mode == "conv" else None
            self.psi = nn.Conv2d(in_ch, bev_channels, 3, padding=1)
            self.out_channels = bev_channels

    def forward(self, occ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """occ [B, C, Z, Y, X] → (F_bev [B, C_bev, Y, X], occupancy logits [B, Z, Y, X])."""
        B, C, Z, Y, X = occ.shape
        logits = self.occupancy(occ)[:, 0]  # [B, Z, Y, X]
        if self.mode == "none":
            return occ.reshape(B, C * Z, Y, X), logits
        if self.mode == "avg":
            return self.psi(occ.mean(2)), logits
        if self.mode == "conv":
            return self.psi(self.collapse(occ)[:, :, 0]), logits
        prob = logits.sigmoid()
        valid = (prob > self.threshold).to(occ.dtype)  # M_z [B, Z, Y, X]
        if self.straight_through and self.training:  # same forward; the task loss also reaches the logits
            valid = valid + (prob - prob.detach())
        reduced = (occ * valid[:, None]).mean(2)  # (1/Z) Σ_z M_z ⊙ F_occ: [B, C, Y, X]
        altitude = altitude_map(valid)  # [B, Y, X]
        return self.psi(torch.cat([reduced, altitude[:, None]], 1)), logits


def altitude_map(valid: torch.Tensor) -> torch.Tensor:
    """Mean altitude index (1..Z) of the valid voxels per pillar, divided by Z; 0 where none.
    valid [B, Z, Y, X] (0/1) → [B, Y, X] in [0, 1]."""
    Z = valid.shape[1]
    index = torch.arange(1, Z + 1, dtype=valid.dtype, device=valid.device).view(1, Z, 1, 1)
    count = valid.sum(1)
    return (valid * index).sum(1) / count.clamp(min=1.0) / Z
