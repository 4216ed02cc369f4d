"""Line of sight: each output voxel's own look at the image, for the decoder (MonoScene's FLoSP,
Cao and de Charette 2022, here beside SAFE instead of in place of it).

SAFE's voxel queries live on the coarse query grid: one query stands for 2 × 2 × 4 output voxels
(3.125 m × 3.125 m × 6.4 m in the tiny preset), and CAFI's transposed convolutions must guess from
its one feature vector which of the four heights inside it hold the roof. On the benchmark that is
where building precision falls (docs/MODEL.md, "Line of sight": alone, 44–57 % below 9.6 m and
10–39 % from 9.6 to 22.4 m). Here every voxel of the *output* grid projects its centre into every
camera and samples the stride-8 feature map there, bilinearly: a voxel above a roof lands on a
pixel that shows what lies behind the building, a voxel on the roof on the roof. With the voxel's
camera depth beside what it samples, a small per-voxel layer turns that into features added to
the decoder's output before the head:

    los(v) = mean over the cameras that see v of  W2 · ReLU(P·f(uv) + w·d / 100 m) + b2

with P (and its bias) a 1 × 1 convolution of the stride-8 map, sampled after it, so the gather reads
`hidden` channels, not 64, and w [hidden] the weight of the voxel's camera z-depth d. W2 and b2 start
at zero, so a model starts as it does without it. The cost is one 4-D GridSample of the output
grid's voxels per camera and one small MatMul per voxel.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from mcop_edge.runtime.grid import EgoGrid

from .depth import RAY_DEPTH_SCALE
from .safe import anchor_points, level_scale, project_anchors

LOS_HIDDEN = 16  # channels sampled per voxel: the hidden layer of the per-voxel MLP


class LineOfSight(nn.Module):
    """(stride-8 map [B·N, C, h, w], ego_to_pixel [B, N, 4, 4]) → features [B, C_out, Z, Y, X] on `grid`."""

    def __init__(self, grid: EgoGrid, channels: int, out_channels: int, hidden: int = LOS_HIDDEN) -> None:
        super().__init__()
        self.shape = grid.shape  # (X, Y, Z)
        self.register_buffer("centres", anchor_points(grid, 1), persistent=False)  # [V, 1, 3], z-major
        self.proj = nn.Conv2d(channels, hidden, 1)  # P, b1
        self.depth = nn.Parameter(torch.randn(hidden))  # w: a different ramp in depth per hidden channel
        self.out = nn.Linear(hidden, out_channels)  # W2, b2
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, feat: torch.Tensor, ego_to_pixel: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
        X, Y, Z = self.shape
        B, N = ego_to_pixel.shape[:2]
        uv, valid, depth = project_anchors(self.centres, ego_to_pixel, image_size)  # [B, N, V, 1, ·]
        V = uv.shape[2]
        scale = level_scale(image_size, [tuple(feat.shape[-2:])])[0].to(uv.device)  # [2]
        grid = (2.0 * uv * scale - 1.0).clamp(-2.0, 2.0).view(B * N, V, 1, 2)
        sampled = F.grid_sample(self.proj(feat), grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)[..., 0]  # [B·N, hidden, V]
        d = depth.view(B * N, 1, V).to(sampled.dtype) / RAY_DEPTH_SCALE
        hidden = torch.relu(sampled + self.depth[:, None] * d)  # [B·N, hidden, V]
        y = (self.out.weight @ hidden + self.out.bias[:, None]).view(B, N, -1, V)  # [B, N, C_out, V]
        cams = valid.view(B, N, 1, V).to(y.dtype)  # the camera sees the voxel's centre
        y = (y * cams).sum(1) / cams.sum(1).clamp(min=1.0)  # [B, C_out, V]
        return y.view(B, -1, Z, Y, X)  # V is z-major
