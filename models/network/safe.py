"""SAFE, the Spatial-Aware Feature Encoder: learned voxel queries that attend to the cameras'
multi-scale features (Voxel-Image Attention) and to each other (Cross-Voxel Attention).

Voxel queries live on a coarse ego grid [X', Y', Z'] and are flattened z-major (index
z·Y'·X' + y·X' + x), so each z-slice is one contiguous (Y', X') map: Cross-Voxel Attention treats
the slices as the levels of multi-scale deformable attention, which decomposes 3-D sampling into
4-D `grid_sample` calls (exportable everywhere).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from mcop_edge.runtime.grid import EgoGrid

from .autocast import float32
from .backbone import FIRST_LEVEL_STRIDE
from .deform_attn import MSDeformAttn, ms_deform_attn
from .depth import RayDepthMix, anchor_depth_weight


@dataclass(frozen=True)
class SAFEConfig:
    query_grid: EgoGrid  # coarse grid of the voxel queries
    embed_dims: int = 64  # channels of every query and feature map
    num_heads: int = 4
    num_levels: int = 3  # FPN levels the queries read
    first_stride: int = FIRST_LEVEL_STRIDE  # of the first of them; each further one doubles it
    anchors: int = 4  # reference heights per query inside its voxel (Voxel-Image Attention)
    image_points: int = 2  # sampling points per anchor, head and level (P_s / anchors)
    voxel_points: int = 4  # sampling points per head and z-slice (P_r)
    layers: int = 2  # encoder layers (each: image attention, voxel attention, FFN)
    ffn_dims: int = 128
    ray_depth: bool = False  # each camera's samples mixed with its anchors' camera depth (depth.RayDepthMix)


def anchor_points(grid: EgoGrid, anchors: int) -> torch.Tensor:
    """Ego coordinates [Q, A, 3] of `anchors` heights inside each voxel of `grid`, z-major order."""
    X, Y, Z = grid.shape
    dx, dy, dz = grid.voxel_size
    lo = grid.lower
    x = lo[0] + (torch.arange(X, dtype=torch.float64) + 0.5) * dx
    y = lo[1] + (torch.arange(Y, dtype=torch.float64) + 0.5) * dy
    z0 = lo[2] + torch.arange(Z, dtype=torch.float64) * dz
    frac = (torch.arange(anchors, dtype=torch.float64) + 0.5) / anchors
    zz, yy, xx = torch.meshgrid(z0, y, x, indexing="ij")  # [Z, Y, X]
    pts = torch.stack([xx[..., None].expand(-1, -1, -1, anchors), yy[..., None].expand(-1, -1, -1, anchors),
                       zz[..., None] + frac * dz], dim=-1)  # [Z, Y, X, A, 3]
    return pts.reshape(-1, anchors, 3).float()


def project_anchors(anchors_ego: torch.Tensor, ego_to_pixel: torch.Tensor, image_size: tuple[int, int],
                    eps: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normalised image coordinates [B, N, Q, A, 2] in [0, 1] (0 and 1 = outer pixel edges) of ego
    anchors [Q, A, 3] in N cameras (ego_to_pixel [B, N, 4, 4]), a bool [B, N, Q, A] of those in
    front of the camera and inside the image, and their camera z-depth [B, N, Q, A] in metres."""
    W, H = image_size
    Q, A, _ = anchors_ego.shape
    homog = torch.cat([anchors_ego, torch.ones_like(anchors_ego[..., :1])], -1).reshape(1, 1, Q * A, 4).float()
    with float32(ego_to_pixel.device):  # u·d is ~1e4: bfloat16 would be pixels off
        cam = homog @ ego_to_pixel.float().transpose(-1, -2)  # [B, N, Q·A, 4]: (u·d, v·d, d, 1)
    depth = cam[..., 2:3]
    uv = cam[..., :2] / depth.clamp(min=eps)  # pixel coordinates, centres at integers
    scale = torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
    norm = (uv + 0.5) / scale
    valid = (depth[..., 0] > eps) & (norm >= 0).all(-1) & (norm <= 1).all(-1)
    B, N = ego_to_pixel.shape[:2]
    return norm.view(B, N, Q, A, 2), valid.view(B, N, Q, A), depth.view(B, N, Q, A)


def level_scale(image_size: tuple[int, int], level_shapes: list[tuple[int, int]],
                first_stride: int = FIRST_LEVEL_STRIDE) -> torch.Tensor:
    """Per FPN level, (x, y) factors [L, 2] from image-normalised coordinates to the level's own:
    a level of (h, w) cells at stride s covers w·s × h·s pixels, more than a W × H image whose sides
    are not multiples of s (1600 × 900 at stride 64: 960 rows of 900). 1 where the sides divide."""
    W, H = image_size
    rows = [(W / (w * first_stride * 2**i), H / (h * first_stride * 2**i)) for i, (h, w) in enumerate(level_shapes)]
    return torch.tensor(rows, dtype=torch.float32)


def seen_queries(anchors_valid: torch.Tensor) -> torch.Tensor:
    """The queries some camera of each swarm member sees, for anchors_valid [B, N, Q, A]: index
    [B, Q'] into Q, Q' the most that one member sees (at least 1). Each row holds its member's seen
    queries first, in order, then unseen ones as padding, so the padding's anchors are all invalid."""
    seen = anchors_valid.any(-1).any(1)  # [B, Q]
    # on the meta device (shapes only, nothing to count) every query is kept
    width = seen.shape[1] if seen.is_meta else max(int(seen.sum(1).max()), 1)
    return torch.sort((~seen).to(torch.uint8), dim=1, stable=True).indices[:, :width]  # [B, Q']


def _take(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [B, N, Q, ...] at index [B, Q'] along Q → [B, N, Q', ...]."""
    B, N = x.shape[:2]
    idx = index.view(B, 1, -1, *([1] * (x.dim() - 3))).expand(B, N, -1, *x.shape[3:])
    return x.gather(2, idx)


class VoxelImageAttention(nn.Module):
    """Each voxel query samples every camera's multi-scale features around the projections of its
    anchors; anchors a camera does not see get zero weight, and the result is averaged over the
    cameras that see at least one anchor (cameras that see none contribute nothing).

    Only the queries that some camera of their swarm member sees are sampled (`seen_queries`): for
    the rest every weight is masked, so they get exactly zero before `output_proj`, and no gradient
    through the sampling. One oblique camera sees about a third of the queries, so this is the same
    function, and the same gradients, for about a third of the sampling's work in training.
    """

    def __init__(self, cfg: SAFEConfig) -> None:
        super().__init__()
        C, H, L, A, P = cfg.embed_dims, cfg.num_heads, cfg.num_levels, cfg.anchors, cfg.image_points
        if C % H:
            raise ValueError(f"embed_dims must be divisible by num_heads, got embed_dims={C} and num_heads={H}")
        self.cfg = cfg
        self.sampling_offsets = nn.Linear(C, H * L * A * P * 2)
        self.attention_weights = nn.Linear(C, H * L * A * P)
        self.value_proj = nn.Linear(C, C)
        self.output_proj = nn.Linear(C, C)
        nn.init.zeros_(self.sampling_offsets.weight)
        nn.init.uniform_(self.sampling_offsets.bias, -0.5, 0.5)  # pixels of each level
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        self.ray = RayDepthMix(C, A) if cfg.ray_depth else None

    def forward(self, query: torch.Tensor, anchors_uv: torch.Tensor, anchors_valid: torch.Tensor,
                feats: list[torch.Tensor], scale: torch.Tensor,
                anchors_weight: torch.Tensor | None = None, anchors_depth: torch.Tensor | None = None) -> torch.Tensor:
        """query [B, Q, C]; anchors_uv [B, N, Q, A, 2] normalised to the image; anchors_valid
        [B, N, Q, A]; feats: per level [B·N, C, h, w]; scale [L, 2] from `level_scale`;
        anchors_weight [B, N, Q, A] scales what each anchor samples (depth.py), None: 1;
        anchors_depth [B, N, Q, A] camera z in m, read with `ray_depth` only. Returns [B, Q, C]."""
        B, Q, C = query.shape
        index = seen_queries(anchors_valid)  # [B, Q']
        rows = index[..., None].expand(-1, -1, C)  # [B, Q', C]
        q = query.gather(1, rows)  # [B, Q', C]
        valid = _take(anchors_valid, index)  # [B, N, Q', A]; the padding's are all False
        weight = None if anchors_weight is None else _take(anchors_weight, index)
        depth = None if anchors_depth is None else _take(anchors_depth, index)
        out = self._sample(q, _take(anchors_uv, index), valid, feats, scale, weight, depth)  # [B, Q', C]
        full = query.new_zeros(B, Q, C).scatter(1, rows, out)  # [B, Q, C]; unseen: 0
        return self.output_proj(full)

    def _sample(self, query: torch.Tensor, anchors_uv: torch.Tensor, anchors_valid: torch.Tensor,
                feats: list[torch.Tensor], scale: torch.Tensor, anchors_weight: torch.Tensor | None,
                anchors_depth: torch.Tensor | None) -> torch.Tensor:
        """`forward` for the queries given, before `output_proj`: [B, Q, C]."""
        cfg = self.cfg
        B, Q, C = query.shape
        N = anchors_uv.shape[1]
        H, L, A, P = cfg.num_heads, cfg.num_levels, cfg.anchors, cfg.image_points
        shapes = [(f.shape[-2], f.shape[-1]) for f in feats]
        value = torch.cat([f.flatten(2) for f in feats], -1).transpose(1, 2)  # [B·N, ΣHW, C]
        value = self.value_proj(value).view(B * N, -1, H, C // H)  # [B·N, ΣHW, heads, c]
        sizes = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)  # [L, 2]
        offsets = self.sampling_offsets(query).view(B, 1, Q, H, L, A, P, 2) / sizes[:, None, None, :]
        ref = anchors_uv.view(B, N, Q, 1, 1, A, 1, 2) * scale.to(query.dtype).view(1, 1, 1, 1, L, 1, 1, 2)
        loc = (ref + offsets).view(B * N, Q, H, L, A * P, 2)  # [B·N, Q, heads, L, A·P, 2]
        weights = self.attention_weights(query).view(B, 1, Q, H, L * A * P).softmax(-1)
        seen = anchors_valid.to(query.dtype) if anchors_weight is None else anchors_valid * anchors_weight
        seen = seen.view(B, N, Q, 1, 1, A, 1)
        weights = (weights.view(B, 1, Q, H, L, A, P) * seen).view(B * N, Q, H, L, A * P)
        out = ms_deform_attn(value, shapes, loc, weights).view(B, N, Q, C)  # [B, N, Q, C]
        if self.ray is not None:
            out = self.ray(out, anchors_depth)  # [B, N, Q, C]
        cams = anchors_valid.any(-1).to(query.dtype)  # [B, N, Q]: camera sees the query
        return (out * cams[..., None]).sum(1) / cams.sum(1).clamp(min=1.0)[..., None]  # [B, Q, C]


class CrossVoxelAttention(nn.Module):
    """Deformable attention among voxel queries: z-slices are the levels, (x, y) the sampled plane."""

    def __init__(self, cfg: SAFEConfig) -> None:
        super().__init__()
        X, Y, Z = cfg.query_grid.shape
        self.shape = (X, Y, Z)
        self.attn = MSDeformAttn(cfg.embed_dims, cfg.num_heads, num_levels=Z, num_points=cfg.voxel_points)
        ys, xs = torch.meshgrid((torch.arange(Y) + 0.5) / Y, (torch.arange(X) + 0.5) / X, indexing="ij")
        ref = torch.stack([xs, ys], -1).view(1, Y * X, 1, 2).repeat(1, Z, 1, 1)  # [1, Q, 1, 2], z-major
        self.register_buffer("reference", ref, persistent=False)

    def forward(self, query: torch.Tensor) -> torch.Tensor:
        X, Y, Z = self.shape
        ref = self.reference.expand(query.shape[0], -1, -1, -1)
        return self.attn(query, ref, query, [(Y, X)] * Z)


class SAFELayer(nn.Module):
    def __init__(self, cfg: SAFEConfig) -> None:
        super().__init__()
        C = cfg.embed_dims
        self.image_attn = VoxelImageAttention(cfg)
        self.voxel_attn = CrossVoxelAttention(cfg)
        self.ffn = nn.Sequential(nn.Linear(C, cfg.ffn_dims), nn.ReLU(inplace=True), nn.Linear(cfg.ffn_dims, C))
        self.norms = nn.ModuleList(nn.LayerNorm(C) for _ in range(3))

    def forward(self, query, anchors_uv, anchors_valid, feats, scale, anchors_weight=None, anchors_depth=None):
        query = self.norms[0](query + self.image_attn(query, anchors_uv, anchors_valid, feats, scale, anchors_weight,
                                                      anchors_depth))
        query = self.norms[1](query + self.voxel_attn(query))
        return self.norms[2](query + self.ffn(query))


class SAFE(nn.Module):
    """Voxel queries → F_occ [B, C, Z', Y', X'] from multi-scale camera features."""

    def __init__(self, cfg: SAFEConfig) -> None:
        super().__init__()
        X, Y, Z = cfg.query_grid.shape
        self.cfg = cfg
        self.queries = nn.Parameter(torch.randn(X * Y * Z, cfg.embed_dims) * 0.02)  # [Q, C], z-major
        self.register_buffer("anchors", anchor_points(cfg.query_grid, cfg.anchors), persistent=False)
        self.layers = nn.ModuleList(SAFELayer(cfg) for _ in range(cfg.layers))

    def forward(self, feats: list[torch.Tensor], ego_to_pixel: torch.Tensor, image_size: tuple[int, int],
                depth_logits: torch.Tensor | None = None, depth_range: float = 0.0,
                depth_sharpness: torch.Tensor | float = 1.0, gate_heights: bool = False) -> torch.Tensor:
        """feats: per level [B·N, C, h, w]; ego_to_pixel [B, N, 4, 4] for images of `image_size` (W, H);
        depth_logits [B·N, bins + 1, h0, w0] of the first level's pixels for depth-aware attention (depth.py),
        their bins over [0, depth_range) m of camera z, or with `gate_heights` of height above the grid's floor,
        which each anchor then compares with its own ego z (the same for every camera)."""
        X, Y, Z = self.cfg.query_grid.shape
        B = ego_to_pixel.shape[0]
        uv, valid, depth = project_anchors(self.anchors, ego_to_pixel, image_size)
        weight = None if depth_logits is None else self.anchor_weights(uv, depth, depth_logits, depth_range,
                                                                       depth_sharpness, gate_heights)
        scale = level_scale(image_size, [tuple(f.shape[-2:]) for f in feats], self.cfg.first_stride).to(uv.device)
        query = self.queries[None].expand(B, -1, -1)
        for layer in self.layers:
            query = layer(query, uv, valid, feats, scale, weight, depth)
        return query.transpose(1, 2).reshape(B, -1, Z, Y, X)  # F_occ [B, C, Z', Y', X']

    def anchor_weights(self, anchors_uv: torch.Tensor, anchors_depth: torch.Tensor, depth_logits: torch.Tensor,
                       depth_range: float, sharpness: torch.Tensor | float, gate_heights: bool) -> torch.Tensor:
        """The depth gate [B, N, Q, A] of the anchors seen at anchors_uv [B, N, Q, A, 2] with camera z
        anchors_depth [B, N, Q, A] (`project_anchors`): `depth.anchor_depth_weight` of their camera z, or with
        `gate_heights` of their ego z, which is the same in every camera and on every UAV's pose."""
        own = self.anchors[..., 2].expand_as(anchors_depth) if gate_heights else anchors_depth  # [B, N, Q, A] m
        return anchor_depth_weight(depth_logits, anchors_uv, own, depth_range, sharpness)
