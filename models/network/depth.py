"""Depth-aware Voxel-Image Attention: a per-pixel depth distribution that tells each voxel query
whether the camera sees its anchors, or sees something in front of or behind them.

Without it, every voxel query along one camera ray reads the same image features, and only the
learned offsets and the cross-voxel attention can tell the voxel where the surface is from the
voxels in front of it and behind it. So one oblique camera smears a building along its rays.
The depth head predicts, on the stride-8 FPN map, a distribution over `bins` depth bins of
`depth_max / bins` metres of camera z, plus one more class "nothing inside the grid". Each anchor
then weighs what it samples by the probability of its own depth at its pixel, relative to the
pixel's most likely bin, raised to a learned sharpness λ = softplus(s) ≥ 0:

    w(anchor) = (P(bin(d) | pixel) / max_b P(b | pixel)) ^ λ     (bilinear in d between bin centres)

A uniform (untrained) distribution, or λ = 0, gives w = 1 everywhere: the attention without depth.
A sharp one with λ = 1 gives w ≈ 1 on the surface and ≈ 0 in front of and behind it. λ starts at
0.13, so an untrained head cannot starve the voxels of features, and the task loss decides how far
to trust the depth (a gate of λ = 1 from the start, with a depth head only 30 % right within one
bin after 800 steps, cut building IoU from 13.7 to 0.7: docs/RESULTS.md). The head is supervised by the
first occupied voxel of the labels along each pixel's ray (`models/data/image_targets.py`), so
every labelled dataset supervises it, not only those with LiDAR or a mesh. docs/MODEL.md, "Depth".
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mcop_edge.models.data.image_targets import cell_centres
from mcop_edge.runtime.classes import FREE, GROUND, ROAD
from mcop_edge.runtime.grid import EgoGrid


class DepthHead(nn.Module):
    """Stride-8 FPN map [B·N, C, h, w] → depth logits [B·N, bins + 1, h, w] (the last: nothing in the grid).
    With `gate`, also the sharpness λ of `anchor_depth_weight`; without, the head is only a training target.
    With `prior`, the head also reads the ground plane's depth of each cell (`depth_prior`, bins + 1
    channels beside the features), and only has to learn where something stands in front of the ground
    (`MCOPConfig.depth_prior`)."""

    def __init__(self, channels: int, bins: int, gate: bool = True, prior: bool = False) -> None:
        super().__init__()
        self.bins = bins
        self.prior = prior
        inputs = channels + (bins + 1 if prior else 0)
        self.net = nn.Sequential(nn.Conv2d(inputs, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
                                 nn.ReLU(inplace=True), nn.Conv2d(channels, bins + 1, 1))
        if gate:  # a parameter nothing reads would stall DistributedDataParallel
            self.raw_sharpness = nn.Parameter(torch.tensor(-2.0))  # λ = softplus(-2) = 0.127 at the start

    def forward(self, feat: torch.Tensor, prior: torch.Tensor | None = None) -> torch.Tensor:
        """feat [B·N, C, h, w], prior [B·N, bins + 1, h, w] exactly when the head has one."""
        if (prior is None) == self.prior:
            raise ValueError("this depth head " + ("reads a ground-plane prior: pass it" if self.prior
                                                   else "has no ground-plane prior: pass None"))
        return self.net(feat if prior is None else torch.cat([feat, prior], 1))

    @property
    def sharpness(self) -> torch.Tensor:
        """λ ≥ 0 of `anchor_depth_weight`."""
        return F.softplus(self.raw_sharpness)


def bin_interpolation(depth: torch.Tensor, bins: int, depth_max: float) -> torch.Tensor:
    """Weights [..., bins] of a camera z-depth [...] m over the bin centres (b + 0.5)·Δ, Δ = depth_max / bins:
    linear between the two nearest centres, clamped to the first and last centre."""
    step = depth_max / bins
    centres = (torch.arange(bins, dtype=depth.dtype, device=depth.device) + 0.5) * step
    d = depth.clamp(min=0.5 * step, max=depth_max - 0.5 * step)
    return (1.0 - (d[..., None] - centres).abs() / step).clamp(min=0.0)


def anchor_depth_weight(depth_logits: torch.Tensor, anchors_uv: torch.Tensor, anchors_depth: torch.Tensor,
                        depth_max: float, sharpness: torch.Tensor | float = 1.0) -> torch.Tensor:
    """How much each anchor's own depth is the one its pixel sees: depth_logits [B·N, bins + 1, h, w];
    anchors_uv [B, N, Q, A, 2] normalised to the image (as `safe.project_anchors` gives them; the
    stride-8 map covers the tiny and paper images exactly); anchors_depth [B, N, Q, A] camera z in m.
    Returns [B, N, Q, A] in [0, 1]: (P(bin(d)) / max_b P(b))^sharpness at the anchor's pixel
    (bilinear in both)."""
    B, N, Q, A, _ = anchors_uv.shape
    bins = depth_logits.shape[1] - 1
    prob = depth_logits.softmax(1)  # [B·N, bins + 1, h, w]
    grid = (2.0 * anchors_uv - 1.0).clamp(-2.0, 2.0).view(B * N, Q * A, 1, 2)
    at = F.grid_sample(prob, grid, mode="bilinear", padding_mode="zeros",
                       align_corners=False)[..., 0]  # [B·N, bins + 1, Q·A]
    interp = bin_interpolation(anchors_depth.reshape(B * N, Q * A), bins, depth_max)  # [B·N, Q·A, bins]
    own = (at[:, :bins] * interp.transpose(1, 2)).sum(1)  # [B·N, Q·A]
    peak = at.amax(1).clamp(min=1e-6)
    ratio = (own / peak).clamp(min=1e-6)
    return torch.exp(sharpness * torch.log(ratio)).view(B, N, Q, A)


def _det3(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """det[a, b, c] = a · (b × c) of 3-vectors [..., 3] (broadcast) → [...]."""
    return (a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1])
            + a[..., 1] * (b[..., 2] * c[..., 0] - b[..., 0] * c[..., 2])
            + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]))


def ground_plane_depth(ego_to_pixel: torch.Tensor, cells_hw: tuple[int, int], stride: int,
                       grid: EgoGrid) -> torch.Tensor:
    """Camera z [B·N, h, w] in m at which the ray through the centre of each cell of a stride-`stride`
    map of `cells_hw` (h, w) meets the top of `grid`'s ground layer (the plane z = one voxel, EgoGrid)
    inside the grid's footprint; −1 where it meets it behind the camera, outside the footprint, or
    not at all. ego_to_pixel [B·N, 4, 4]. The cells' centres are `image_targets.cell_centres`, so this
    is the first-hit target (`image_targets.first_hit`) of a world with nothing on the ground.

    With m_i the columns of ego_to_pixel's first three rows, a point (x, y, g) of the plane is seen
    at x·m_0 + y·m_1 + q = d·r, q = g·m_2 + m_3, r = (u, v, 1); Cramer's rule gives
    d = det[m_0, m_1, q] / D, x = −det[q, m_1, r] / D, y = −det[m_0, q, r] / D, D = det[m_0, m_1, r].
    Standard ONNX ops only (no matrix inverse): the encoder graph computes it from its input."""
    h, w = cells_hw
    P = ego_to_pixel[:, :3, :].float()  # [B·N, 3, 4]
    m0, m1 = P[:, None, None, :, 0], P[:, None, None, :, 1]  # [B·N, 1, 1, 3]
    q = grid.voxel_size[2] * P[:, None, None, :, 2] + P[:, None, None, :, 3]
    u, v = cell_centres(cells_hw, stride)  # [h·w] each, row-major: constants of the graph
    r = torch.tensor(np.stack([u, v, np.ones_like(u)], -1).reshape(h, w, 3), dtype=P.dtype, device=P.device)
    D = _det3(m0, m1, r)  # [B·N, h, w]
    meets = D.abs() > 1e-9
    D = torch.where(meets, D, torch.ones_like(D))
    d, x, y = _det3(m0, m1, q) / D, -_det3(q, m1, r) / D, -_det3(m0, q, r) / D
    ex, ey, _ = grid.extent
    inside = meets & (d > 0) & (x.abs() < ex / 2) & (y.abs() < ey / 2)
    return torch.where(inside, d, torch.full_like(d, -1.0))


def depth_prior(depth: torch.Tensor, bins: int, depth_max: float) -> torch.Tensor:
    """What a depth map [B·N, h, w] in m says, as the depth head's classes [B·N, bins + 1, h, w]:
    `bin_interpolation` where 0 < d < depth_max, else all of it in the last class ("nothing in the
    grid"). Each cell's channels sum to 1."""
    inside = ((depth > 0) & (depth < depth_max)).to(depth.dtype)  # [B·N, h, w]
    near = bin_interpolation(depth, bins, depth_max) * inside[..., None]  # [B·N, h, w, bins]
    return torch.cat([near, (1.0 - inside)[..., None]], -1).permute(0, 3, 1, 2)


def known_depth_logits(depth: torch.Tensor, bins: int, depth_max: float, spill: float = 0.02) -> torch.Tensor:
    """Depth logits [B·N, bins + 1, h, w] that know the depth: each pixel's first-hit camera z [B·N, h, w]
    in m (inf: nothing inside the grid) put into its bin (the last class past `depth_max` or at inf),
    log(1 − spill) there and log(spill / bins) in every other class. In place of the depth head for
    `anchor_depth_weight`, they give the gate of a perfect depth head: the ceiling of depth-aware
    attention, measured with `train --depth-oracle on` (ground truth in, so a diagnostic, not a model
    to deploy)."""
    b = (depth / (depth_max / bins)).floor().clamp(min=0, max=bins)  # [B·N, h, w]; inf and ≥ depth_max → bins
    b = torch.where(torch.isfinite(depth), b, torch.full_like(b, bins)).long()
    onehot = F.one_hot(b, bins + 1).permute(0, 3, 1, 2).to(depth.dtype)  # [B·N, bins + 1, h, w]
    return torch.log(onehot * (1.0 - spill) + (1.0 - onehot) * (spill / bins))


def ground_mixed_logits(depth_logits: torch.Tensor, prior: torch.Tensor, class_logits: torch.Tensor) -> torch.Tensor:
    """The gate's depth logits [B·N, bins + 1, h, w] with `MCOPConfig.ground_gate`: the ground plane's depth
    `prior` [B·N, bins + 1, h, w] where the image class head's class_logits [B·N, classes, h, w] see
    ground, road or nothing, the depth head's own elsewhere, mixed by that probability p:
    log(p · prior + (1 − p) · softmax(depth_logits)), floored at 1e-6. A building pixel keeps the
    head's depth, which the plane would put behind the facade."""
    cls = class_logits.softmax(1)
    p = (cls[:, GROUND] + cls[:, ROAD] + cls[:, FREE])[:, None]  # [B·N, 1, h, w]
    return torch.log((p * prior + (1.0 - p) * depth_logits.softmax(1)).clamp(min=1e-6))


RAY_DEPTH_SCALE = 100.0  # m: `RayDepthMix` reads the anchors' camera z as d / 100


class RayDepthMix(nn.Module):
    """What one camera's samples say, mixed with how far along that camera's rays the query lies.

    Every voxel query along one camera ray reads the same pixels, and the learned queries cannot
    know their own depth along the ray: the camera's pitch and the UAV's altitude change from one
    UAV to the next. This gives each camera's sampled features x [..., C] of a query the camera
    z-depths d [..., A] of its anchors, before the mean over the cameras:

        x + W2 · ReLU(W1 · [x, d / 100 m] + b1) + b2

    so that the next layers can weigh "a facade in these pixels" against "this voxel is nearer to
    the camera than that". No depth target: the task loss alone teaches it, unlike the depth head
    above. W2 and b2 start at zero, so the attention starts as it is without it.
    """

    def __init__(self, channels: int, anchors: int) -> None:
        super().__init__()
        self.mix = nn.Linear(channels + anchors, channels)
        self.out = nn.Linear(channels, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, sampled: torch.Tensor, anchors_depth: torch.Tensor) -> torch.Tensor:
        """sampled [..., C], anchors_depth [..., A] m → [..., C]."""
        mixed = torch.relu(self.mix(torch.cat([sampled, anchors_depth / RAY_DEPTH_SCALE], -1)))
        return sampled + self.out(mixed)


def first_hit_height(depth: torch.Tensor, ego_to_pixel: torch.Tensor, stride: int) -> torch.Tensor:
    """Ego z [M, h, w] in m (the grid's floor is z = 0, EgoGrid) of the points at camera z-depth
    depth [M, h, w] (inf: nothing hit, kept inf) on the rays through the centres of a stride-`stride`
    map's cells (`image_targets.cell_centres`), for cameras ego_to_pixel [M, 4, 4]: of the first
    hits, the height of the surface each cell sees, the depth head's target with
    `MCOPConfig.depth_space` "height". The ego point is inv(ego_to_pixel) · (u·d, v·d, d, 1)."""
    M, h, w = depth.shape
    u, v = cell_centres((h, w), stride)  # [h·w] each, row-major
    uv1 = torch.tensor(np.stack([u, v, np.ones_like(u)]), dtype=torch.float64, device=depth.device)  # [3, h·w]
    inv = torch.linalg.inv(ego_to_pixel.double())  # [M, 4, 4]
    ray = inv[:, 2, :3] @ uv1  # [M, h·w]: ego z per metre of camera z
    hit = torch.isfinite(depth)
    d = torch.where(hit, depth, torch.zeros_like(depth)).double().view(M, -1)  # [M, h·w]
    z = (d * ray + inv[:, 2, 3:]).view(M, h, w).to(depth.dtype)
    return torch.where(hit, z, torch.full_like(z, float("inf")))


def depth_bin_target(depth: torch.Tensor, bins: int, depth_max: float) -> torch.Tensor:
    """Class [...] long of camera z-depths [...] m: the bin floor(d / Δ), and `bins` ("nothing in the
    grid") where d is inf or ≥ depth_max."""
    step = depth_max / bins
    b = torch.floor(depth.clamp(min=0.0, max=depth_max) / step).long()
    return torch.where(torch.isfinite(depth) & (depth < depth_max), b.clamp(max=bins - 1), torch.full_like(b, bins))


def depth_loss(depth_logits: torch.Tensor, depth: torch.Tensor, depth_max: float) -> torch.Tensor:
    """Cross-entropy of depth logits [M, bins + 1, h, w] against camera z-depths [M, h, w] (inf: no hit)."""
    return F.cross_entropy(depth_logits, depth_bin_target(depth, depth_logits.shape[1] - 1, depth_max))
