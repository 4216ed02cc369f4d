"""The network's hot modules rewritten for onnxruntime's CPU kernels: the same function of the same
weights, in the shapes those kernels run fast. The export swaps them in (`runtime_form(model)`)
before tracing; training and `mcop-edge eval` keep the modules of models/network/, which are the
reference these forms are tested against (tests/export/test_runtime_forms.py).

What changes, and why (docs/EXPORT.md, "Shaped for the runtime"):
- **Voxel-Image Attention**: only the voxel queries some camera sees are sampled (NonZero, Gather,
  ScatterND); a query no camera sees gets exactly the zeros the reference computes. The levels are
  zero-padded to the first level's size, so one GridSample call samples every (camera, level, head)
  without a Concat. The division by the level sizes, the [0, 1] → [-1, 1] map and the anchors'
  projected positions are folded into one MatMul, and anchors a camera does not see are moved
  outside the image (GridSample reads zeros there, as their zero weight gives in the reference).
- **Cross-Voxel Attention**: one GridSample over every (z-slice, head); the constant reference
  points and the offset scaling are folded into the offset projection.
- **Occupancy head**: Softplus, which onnxruntime computes element by element, as
  Relu(y) + Log(1 + Exp(-|y|)) in chunks along z that stay in cache (a Relu or SiLU head keeps its
  activation; onnxruntime fuses a Relu into the convolution).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from mcop_edge.models.network.cafi import OccupancyHead
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.models.network.safe import CrossVoxelAttention, VoxelImageAttention, level_scale

OUTSIDE = 10.0  # a normalised image position far outside every level: GridSample reads zeros there
HEAD_CHUNKS = 4  # z-chunks of the occupancy head (each chunk's 128-channel activations ≈ 8 MB)


class FastVoxelImageAttention(nn.Module):
    """`VoxelImageAttention` for one swarm member (B = 1) with N cameras and L levels."""

    def __init__(self, ref: VoxelImageAttention, level_shapes: list[tuple[int, int]],
                 image_size: tuple[int, int]) -> None:
        super().__init__()
        cfg = ref.cfg
        C, H, L, A, P = cfg.embed_dims, cfg.num_heads, cfg.num_levels, cfg.anchors, cfg.image_points
        if len(level_shapes) != L:
            raise ValueError(f"expected {L} level shapes, got {level_shapes}")
        self.C, self.H, self.L, self.A, self.P = C, H, L, A, P
        self.level_shapes = [tuple(s) for s in level_shapes]
        h0, w0 = self.level_shapes[0]
        if any(h > h0 or w > w0 for h, w in self.level_shapes):
            raise ValueError(f"the first level must be the largest, got {level_shapes}")
        # grid columns (head, level, anchor, point, xy) in GridSample's [-1, 1] of the padded map, with
        # k_l = level_scale (the image's share of what level l covers):
        # g = 2·(k_l·uv + offset / size_l)·(size_l / size_0) − 1 = 2·k_l·uv·(size_l / size_0) + 2·offset / size_0 − 1
        size = torch.tensor([[w, h] for h, w in self.level_shapes], dtype=torch.float64)  # [L, 2]
        k = level_scale(image_size, self.level_shapes, cfg.first_stride).double()  # [L, 2]
        ratio = (k * size / size[0]).view(1, L, 1, 1, 2).expand(H, L, A, P, 2)
        inv0 = (2.0 / size[0]).view(1, 1, 1, 1, 2).expand(H, L, A, P, 2)
        w_off = ref.sampling_offsets.weight.detach().double().view(H, L, A, P, 2, C) * inv0[..., None]
        b_off = ref.sampling_offsets.bias.detach().double().view(H, L, A, P, 2) * inv0 - 1.0
        w_uv = torch.zeros(H, L, A, P, 2, A, 2, dtype=torch.float64)  # from (anchor, xy) of the projected uv
        for a in range(A):
            for xy in range(2):
                w_uv[:, :, a, :, xy, a, xy] = 2.0 * ratio[:, :, a, :, xy]
        weight = torch.cat([w_off.reshape(-1, C), w_uv.reshape(-1, A * 2)], 1)  # [cols, C + 2A]
        self.register_buffer("grid_weight", weight.t().float().contiguous())  # [C + 2A, cols]
        self.register_buffer("grid_bias", b_off.reshape(-1).float())
        self.attention_weights = copy.deepcopy(ref.attention_weights)
        self.value_proj = copy.deepcopy(ref.value_proj)
        self.output_proj = copy.deepcopy(ref.output_proj)
        self.ray = copy.deepcopy(ref.ray)

    def forward(self, query: torch.Tensor, anchors_uv: torch.Tensor, anchors_valid: torch.Tensor,
                feats: list[torch.Tensor], scale: torch.Tensor,
                anchors_weight: torch.Tensor | None = None, anchors_depth: torch.Tensor | None = None) -> torch.Tensor:
        """query [1, Q, C]; anchors_uv [1, N, Q, A, 2]; anchors_valid [1, N, Q, A]; feats: per level
        [N, C, h, w]; `scale` is folded into the grid weights at construction; anchors_weight
        [1, N, Q, A] or None, and anchors_depth [1, N, Q, A], as in the reference. Returns [1, Q, C]."""
        C, H, L, A, P = self.C, self.H, self.L, self.A, self.P
        N, Q = anchors_uv.shape[1], query.shape[1]
        c = C // H
        h0, w0 = self.level_shapes[0]
        # values: one zero-padded map per (camera, level, head) → [N·L·H, c, h0, w0]
        wv, bv = self.value_proj.weight[:, :, None, None], self.value_proj.bias
        maps = [F.pad(F.conv2d(f, wv, bv), (0, w0 - f.shape[-1], 0, h0 - f.shape[-2])) for f in feats]
        value = torch.stack(maps, 1).reshape(N * L * H, c, h0, w0)
        # the queries some camera sees, plus one that none does (so that no tensor is empty: a
        # reshape cannot infer -1 from zero elements); its result lands in a row that is dropped
        valid = anchors_valid[0]  # [N, Q, A]
        index = torch.nonzero(valid.any(-1).any(0))[:, 0]  # [Qv]
        spare = index.new_zeros(1)
        picked = torch.cat([index, spare])  # [Qv + 1]
        q = query[0].index_select(0, picked)  # [Qv + 1, C]
        seen = torch.cat([valid.index_select(1, index), valid.new_zeros(N, 1, A)], 1)  # [N, Qv + 1, A]
        sees = seen.any(-1)  # [N, Qv + 1]: the camera sees the query
        uv = anchors_uv[0].index_select(1, picked)
        uv = torch.where(seen[..., None], uv, OUTSIDE)  # [N, Qv + 1, A, 2]; unseen anchors read zeros
        feat = torch.cat([q[None].expand(N, -1, -1), uv.flatten(2)], -1)  # [N, Qv + 1, C + 2A]
        grid = (feat @ self.grid_weight + self.grid_bias).clamp(-2.0, 2.0)  # [N, Qv + 1, H·L·A·P·2]
        grid = grid.view(N, -1, H, L, A * P, 2).permute(0, 3, 2, 1, 4, 5).reshape(N * L * H, -1, A * P, 2)
        weights = self.attention_weights(q).view(-1, H, L * A * P).softmax(-1)  # [Qv + 1, H, L·A·P]
        weights = weights.view(-1, H, L, A * P).permute(2, 1, 0, 3)  # [L, H, Qv + 1, A·P]
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # [N·L·H, c, Qv + 1, A·P]
        weights = weights.reshape(1, L * H, 1, -1, A * P)
        if anchors_weight is not None:  # per (camera, query, anchor), repeated over the points
            w = anchors_weight[0].index_select(1, picked)  # [N, Qv + 1, A]
            weights = weights * w[:, None, None, :, :, None].expand(-1, -1, -1, -1, -1, P).reshape(N, 1, 1, -1, A * P)
        sampled = sampled.view(N, L * H, c, -1, A * P) * weights
        out = sampled.sum(-1).view(N, L, C, -1).sum(1)  # [N, C, Qv + 1]: channels (head, c)
        if self.ray is not None:  # a camera that does not see the query adds nothing, as in the reference
            depth = anchors_depth[0].index_select(1, picked)  # [N, Qv + 1, A]
            out = self.ray(out.transpose(1, 2), depth) * sees[..., None]  # [N, Qv + 1, C]
            out = out.transpose(1, 2)  # [N, C, Qv + 1]
        if N > 1:  # the mean over the cameras that see the query
            out = (out.sum(0) / sees.sum(0).clamp(min=1)[None]).t()  # [Qv + 1, C]
        else:
            out = out[0].t()
        rows = torch.cat([index, spare + Q])  # the spare's result goes to row Q
        full = query.new_zeros(Q + 1, C).index_copy(0, rows, out)[:Q]  # [Q, C]; unseen queries: 0
        return self.output_proj(full)[None]


class FastCrossVoxelAttention(nn.Module):
    """`CrossVoxelAttention` for B = 1: the z-slices × heads in one GridSample call."""

    def __init__(self, ref: CrossVoxelAttention) -> None:
        super().__init__()
        attn = ref.attn
        X, Y, Z = ref.shape
        H, P, C = attn.num_heads, attn.num_points, attn.embed_dims
        self.shape, self.H, self.P, self.C = (X, Y, Z), H, P, C
        size = torch.tensor([X, Y], dtype=torch.float64)  # every slice is (Y, X)
        scale = (2.0 * attn.offset_scale / size).view(1, 1, 1, 2)  # over (head, slice, point, xy)
        w = attn.sampling_offsets.weight.detach().double().view(H, Z, P, 2, C) * scale[..., None]
        b = attn.sampling_offsets.bias.detach().double().view(H, Z, P, 2) * scale
        ref_xy = 2.0 * ref.reference[0, :, 0].double() - 1.0  # [Q, 2]
        bias = b.reshape(1, -1) + ref_xy[:, None, None, None, :].expand(-1, H, Z, P, 2).reshape(ref_xy.shape[0], -1)
        self.register_buffer("grid_weight", w.reshape(-1, C).t().float().contiguous())  # [C, H·Z·P·2]
        self.register_buffer("grid_bias", bias.float())  # [Q, H·Z·P·2]
        self.attention_weights = copy.deepcopy(attn.attention_weights)
        self.value_proj = copy.deepcopy(attn.value_proj)
        self.output_proj = copy.deepcopy(attn.output_proj)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        """query [1, Q, C] (z-major) → [1, Q, C] (without the residual)."""
        (X, Y, Z), H, P, C = self.shape, self.H, self.P, self.C
        c = C // H
        q = query[0]
        value = self.value_proj(q).view(Z, Y * X, H, c).permute(0, 2, 3, 1).reshape(Z * H, c, Y, X)
        grid = (q @ self.grid_weight + self.grid_bias).clamp(-2.0, 2.0)  # [Q, H·Z·P·2]
        grid = grid.view(-1, H, Z, P, 2).permute(2, 1, 0, 3, 4).reshape(Z * H, -1, P, 2)
        weights = self.attention_weights(q).view(-1, H, Z * P).softmax(-1).view(-1, H, Z, P)
        weights = weights.permute(2, 1, 0, 3).reshape(Z * H, 1, -1, P)  # [Z·H, 1, Q, P]
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # [Z·H, c, Q, P]
        out = (sampled * weights).sum(-1).view(Z, C, -1).sum(0)  # [C, Q]
        return self.output_proj(out.t())[None]


class FastOccupancyHead(nn.Module):
    """`OccupancyHead` as 1 × 1 × 1 convolutions in chunks along z, with Softplus(y) written as
    Relu(y) + Log(1 + Exp(-|y|)); another activation stays as it is (onnxruntime fuses a Relu into
    the Conv)."""

    def __init__(self, ref: OccupancyHead, chunks: int = HEAD_CHUNKS) -> None:
        super().__init__()
        self.mlp = copy.deepcopy(ref.mlp)
        self.chunks = chunks

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, C, Z, Y, X] → logits [B, classes, Z, Y, X]."""
        first, act, second = self.mlp
        softplus = isinstance(act, nn.Softplus)
        outs = []
        for part in x.chunk(min(self.chunks, x.shape[2]), dim=2):
            y = first(part)
            outs.append(second(torch.relu(y) + torch.log(1.0 + torch.exp(-y.abs())) if softplus else act(y)))
        return torch.cat(outs, 2)


def runtime_form(model: MCOP) -> MCOP:
    """A copy of `model` (eval mode) whose hot modules are the forms above; `model` is untouched."""
    fast = copy.deepcopy(model).eval()
    W, H = fast.cfg.image_size
    shapes = level_shapes(fast, (H, W))
    for layer in fast.safe.layers:
        layer.image_attn = FastVoxelImageAttention(layer.image_attn, shapes, (W, H))
        layer.voxel_attn = FastCrossVoxelAttention(layer.voxel_attn)
    fast.head = FastOccupancyHead(fast.head)
    return fast


def level_shapes(model: MCOP, image_hw: tuple[int, int]) -> list[tuple[int, int]]:
    """(h, w) of each FPN level for an image of `image_hw`."""
    with torch.no_grad():
        feats = model.fpn(model.backbone(torch.zeros(1, 3, *image_hw)))
    return [tuple(f.shape[-2:]) for f in feats]
