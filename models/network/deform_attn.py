"""Multi-scale deformable attention (Deformable DETR), built on 4-D `grid_sample` only.

`ms_deform_attn` keeps the de-facto signature of Deformable DETR / mmcv (docs/ARCHITECTURE.md §4), so a fused
kernel can replace it; this version exports to standard ONNX (GridSample on 4-D input, bilinear,
zeros padding, align_corners=False: onnxruntime's fast path) and runs on TensorRT and OpenVINO.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def ms_deform_attn(value: torch.Tensor, spatial_shapes: torch.Tensor | Sequence[tuple[int, int]],
                   sampling_locations: torch.Tensor, attention_weights: torch.Tensor) -> torch.Tensor:
    """Sample multi-scale values at fractional locations and sum them with attention weights.

    Args:
        value: [B, ΣHW, heads, C/heads], the levels flattened row-major one after the other.
        spatial_shapes: [L, 2] (H, W) per level, a tensor or a sequence of int pairs.
        sampling_locations: [B, Q, heads, L, P, 2] as (x, y) in [0, 1] of each level's image
            (0 and 1 are the outer edges of the border pixels; outside samples read zeros).
        attention_weights: [B, Q, heads, L, P], usually softmax-normalised over L·P.

    Returns:
        [B, Q, heads·C/heads].
    """
    B, _, heads, head_dim = value.shape
    _, Q, _, L, P, _ = sampling_locations.shape
    shapes = [(int(h), int(w)) for h, w in spatial_shapes]
    value_levels = value.split([h * w for h, w in shapes], dim=1)
    # grid_sample wants [-1, 1]; points far outside read zeros either way, and clamping them keeps
    # grid_sample's index arithmetic in range (huge coordinates crash its CPU backward)
    grids = (2.0 * sampling_locations - 1.0).clamp(-2.0, 2.0)
    weights = attention_weights.transpose(1, 2).flatten(0, 1)  # [B·heads, Q, L, P]
    out = 0.0
    for lvl, (h, w) in enumerate(shapes):  # summed level by level: no [B·heads, c, Q, L·P] stack to copy
        v = value_levels[lvl].flatten(2).transpose(1, 2).reshape(B * heads, head_dim, h, w)  # [B·heads, c, h, w]
        g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)  # [B·heads, Q, P, 2]
        sampled = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B·heads, c, Q, P]
        out = out + (sampled * weights[:, None, :, lvl]).sum(-1)  # [B·heads, c, Q]
    return out.view(B, heads * head_dim, Q).transpose(1, 2).contiguous()  # [B, Q, C]


class MSDeformAttn(nn.Module):
    """Deformable attention of queries to multi-scale maps around per-query reference points.

    The offsets are predicted per head, level and point from the query, in units of each level's
    size (so they scale with resolution); the attention weights are a softmax over levels × points.
    """

    def __init__(self, embed_dims: int = 64, num_heads: int = 4, num_levels: int = 3, num_points: int = 4,
                 offset_scale: float = 1.0) -> None:
        super().__init__()
        if embed_dims % num_heads != 0:
            raise ValueError(f"embed_dims must be divisible by num_heads, got embed_dims={embed_dims} "
                             f"and num_heads={num_heads}")
        for name, v in (("num_heads", num_heads), ("num_levels", num_levels), ("num_points", num_points)):
            if v < 1:
                raise ValueError(f"{name} must be at least 1, got {v}")
        self.embed_dims, self.num_heads = embed_dims, num_heads
        self.num_levels, self.num_points = num_levels, num_points
        self.offset_scale = offset_scale
        self.sampling_offsets = nn.Linear(embed_dims, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dims, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(embed_dims, embed_dims)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # offsets start on a ring of directions, one per head, growing with the point index
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * torch.pi / self.num_heads)
        ring = torch.stack([angles.cos(), angles.sin()], -1)  # [heads, 2]
        ring = ring / ring.abs().max(-1, keepdim=True).values
        bias = ring[:, None, None, :].repeat(1, self.num_levels, self.num_points, 1)
        bias = bias * torch.arange(1, self.num_points + 1, dtype=torch.float32)[None, None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, value: torch.Tensor,
                spatial_shapes: Sequence[tuple[int, int]], value_mask: torch.Tensor | None = None) -> torch.Tensor:
        """query [B, Q, C]; reference_points [B, Q, L, 2] (x, y) in [0, 1] per level (or [B, Q, 1, 2]
        for all levels); value [B, ΣHW, C]; value_mask [B, ΣHW] True where a value is padding.
        Returns [B, Q, C] (without the residual)."""
        B, Q, C = query.shape
        if C != self.embed_dims or value.shape[-1] != self.embed_dims:
            raise ValueError(f"query and value must have {self.embed_dims} channels, got {C} and {value.shape[-1]}")
        if len(spatial_shapes) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} levels, got spatial_shapes {list(spatial_shapes)}")
        H, L, P = self.num_heads, self.num_levels, self.num_points
        v = self.value_proj(value)
        if value_mask is not None:
            v = v.masked_fill(value_mask[..., None], 0.0)
        v = v.view(B, -1, H, C // H)  # [B, ΣHW, heads, c]
        offsets = self.sampling_offsets(query).view(B, Q, H, L, P, 2)
        sizes = torch.tensor([[w, h] for h, w in spatial_shapes], dtype=query.dtype, device=query.device)  # [L, 2]
        locations = reference_points[:, :, None, :, None, :] + \
            self.offset_scale * offsets / sizes[None, None, None, :, None, :]  # [B, Q, heads, L, P, 2]
        weights = self.attention_weights(query).view(B, Q, H, L * P).softmax(-1).view(B, Q, H, L, P)
        return self.output_proj(ms_deform_attn(v, spatial_shapes, locations, weights))
