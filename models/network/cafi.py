"""CAFI, Cross-Agent Feature Integration: aggregate what the peers sent, lift it into a volume, fuse
it with the ego's F_occ, and decode to the output grid.

Aggregation rule: the masked mean over peers — each cell averages the features of the peers that
sent it (a cell nobody sent is zero) — with the "received" cell mask as an extra channel, so the
network knows where nothing arrived. With zero peers the received map is all zeros and the mask is
empty: the same graph predicts from the ego's own features.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint


def aggregate(features: list[torch.Tensor], masks: list[torch.Tensor], like: torch.Tensor) -> tuple[torch.Tensor,
                                                                                                     torch.Tensor]:
    """Masked mean of per-peer features [B, C, Y, X] with cell masks [B, Y, X]; `like` [B, C, Y, X]
    gives shape and dtype when there are no peers. Returns (features [B, C, Y, X], mask [B, Y, X])."""
    if not features:
        return torch.zeros_like(like), torch.zeros_like(like[:, 0], dtype=torch.bool)
    count = torch.stack([m.to(like.dtype) for m in masks]).sum(0)  # [B, Y, X]
    total = torch.stack(features).sum(0)  # [B, C, Y, X] (unselected cells are already zero)
    return total / count.clamp(min=1.0)[:, None], count > 0


class ConvBlock3d(nn.Sequential):
    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__(nn.Conv3d(in_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm3d(out_ch),
                         nn.ReLU(inplace=True))


class ResBlock3d(nn.Module):
    def __init__(self, ch: int) -> None:
        super().__init__()
        self.body = nn.Sequential(ConvBlock3d(ch, ch), nn.Conv3d(ch, ch, 3, padding=1, bias=False), nn.BatchNorm3d(ch))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(x + self.body(x))


class RefineBlock3d(nn.Module):
    """relu(x + BN(conv3×3×3(x))) on [B, C, Z, Y, X]: each voxel sees its neighbours at a resolution the
    transposed convolutions reach without it (their kernel is their stride, so a child voxel reads its
    parent cell alone). The batch norm's scale starts at 0, so on the ReLU output of an upsampling step
    the block starts as the identity: a fine-tune (`train --init`) can add it to a trained decoder."""

    def __init__(self, ch: int) -> None:
        super().__init__()
        self.conv = nn.Conv3d(ch, ch, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm3d(ch)
        nn.init.zeros_(self.norm.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.norm(self.conv(x)))


class CAFI(nn.Module):
    """(F_occ [B, C, Z', Y', X'], received [B, C_bev, Y', X'], mask [B, Y', X']) → voxel features
    [B, C_out, Z, Y, X] at the output grid (upsampled by `scale` = (sz, sy, sx)). With `refine`, a
    RefineBlock3d after the upsampling step that reaches the output's x-y resolution (tiny: at
    Z/2 × Y × X, after the (2, 2, 2) step)."""

    def __init__(self, occ_channels: int, bev_channels: int, z_cells: int, scale: tuple[int, int, int],
                 lift_channels: int = 16, fuse_channels: int = 32, out_channels: int = 16,
                 refine: bool = False) -> None:
        super().__init__()
        self.z_cells = z_cells
        height = torch.linspace(0.0, 1.0, z_cells).view(1, 1, z_cells, 1, 1)  # the height channel of the lift
        self.register_buffer("height", height, persistent=False)
        # the lift: the received map (plus mask) repeated over z with a height channel, then a 3-D conv
        self.lift = ConvBlock3d(bev_channels + 2, lift_channels)
        self.fuse = ConvBlock3d(occ_channels + lift_channels, fuse_channels)
        self.res = ResBlock3d(fuse_channels)
        layers, ch = [], fuse_channels
        self.refine_after, refine_ch = -1, fuse_channels  # index of the up layer the refine follows (-1: before all)
        for s in _factor_steps(scale):
            nxt = max(out_channels, ch // 2)
            layers += [nn.ConvTranspose3d(ch, nxt, kernel_size=s, stride=s, bias=False), nn.BatchNorm3d(nxt),
                       nn.ReLU(inplace=True)]
            ch = nxt
            if s[1] > 1 or s[2] > 1:  # the last step that upsamples y or x is the one that reaches their resolution
                self.refine_after, refine_ch = len(layers) - 1, ch
        self.up = nn.Sequential(*layers)  # the refine is not inside it: the up layers keep their checkpoint names
        self.refine = RefineBlock3d(refine_ch) if refine else None
        self.out_channels = ch

    def forward(self, occ: torch.Tensor, received: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, _, Z, Y, X = occ.shape
        bev = torch.cat([received, mask[:, None].to(occ.dtype)], 1)  # [B, C_bev + 1, Y, X]
        vol = torch.cat([bev[:, :, None].expand(-1, -1, Z, -1, -1), self.height.to(occ.dtype).expand(B, 1, Z, Y, X)], 1)
        x = self.fuse(torch.cat([occ, self.lift(vol)], 1))  # [B, fuse, Z', Y', X']
        return self.decode(self.res(x))  # [B, C_out, Z, Y, X]

    def decode(self, x: torch.Tensor) -> torch.Tensor:
        """The upsampling steps (and the refine block) from [B, fuse, Z', Y', X'] to [B, C_out, Z, Y, X]."""
        if self.refine is not None and self.refine_after < 0:
            x = self.refine(x)
        for i, layer in enumerate(self.up):
            x = layer(x)
            if self.refine is not None and i == self.refine_after:
                x = self.refine(x)  # tiny: [B, C_dec, Z/2, Y, X]
        return x


def _factor_steps(scale: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    """Split an upsampling (sz, sy, sx) into steps of at most 2 per axis: (4, 2, 2) → (2, 2, 2), (2, 1, 1)."""
    steps, s = [], list(scale)
    for v in s:
        if v < 1 or v & (v - 1):
            raise ValueError(f"upsampling factors must be powers of two, got {scale}")
    while any(v > 1 for v in s):
        steps.append(tuple(2 if v > 1 else 1 for v in s))
        s = [v // 2 if v > 1 else 1 for v in s]
    return steps


# the head's hidden activation: the paper's softplus, or one onnxruntime computes faster (docs/EXPORT.md)
HEAD_ACTIVATIONS = {"softplus": nn.Softplus, "relu": nn.ReLU, "silu": nn.SiLU}
TRAIN_CHUNK = 4096  # voxels per chunk of the head in training: its [4096, 128] hidden layer stays in cache


class OccupancyHead(nn.Module):
    """The paper's 2-layer MLP per voxel (hidden 128, softplus or `activation`) → class logits [B, classes, Z, Y, X]."""

    def __init__(self, in_channels: int, num_classes: int = 7, hidden: int = 128,
                 activation: str = "softplus") -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Conv3d(in_channels, hidden, 1), HEAD_ACTIVATIONS[activation](),
                                 nn.Conv3d(hidden, num_classes, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # the 1 × 1 × 1 convolutions as matrix products over channels-last voxels: the same function
        # of the same weights, ~2× faster to train on CPU than Conv3d, whose batch-1 backward is slow
        y = x.permute(0, 2, 3, 4, 1)  # [B, Z, Y, X, C] (positive axes: the ONNX exporter writes them as given)
        mlp = self._checkpointed if self.training and torch.is_grad_enabled() else self._mlp
        return mlp(y).permute(0, 4, 1, 2, 3)  # [B, classes, Z, Y, X]

    def _mlp(self, x: torch.Tensor) -> torch.Tensor:
        """[..., C] → [..., classes]."""
        first, act, second = self.mlp
        return F.linear(act(F.linear(x, first.weight.flatten(1), first.bias)), second.weight.flatten(1), second.bias)

    def _checkpointed(self, x: torch.Tensor) -> torch.Tensor:
        """`_mlp` on TRAIN_CHUNK voxels at a time, each chunk's hidden layer recomputed in the backward
        instead of kept: the [voxels, hidden] activations (134 MB each for 4 UAVs) are never held whole,
        and the head trains in about half the time (docs/RESULTS.md, "A training step 0.83× as long")."""
        voxels = x.reshape(-1, x.shape[-1])  # [N, C]
        out = torch.cat([checkpoint(self._mlp, part, use_reentrant=False) for part in voxels.split(TRAIN_CHUNK)])
        return out.view(*x.shape[:-1], -1)  # [..., classes]
