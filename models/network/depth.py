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

import torch
import torch.nn.functional as F
from torch import nn


class DepthHead(nn.Module):
    """Stride-8 FPN map [B·N, C, h, w] → depth logits [B·N, bins + 1, h, w] (the last: nothing in the grid).
    With `gate`, also the sharpness λ of `anchor_depth_weight`; without, the head is only a training target."""

    def __init__(self, channels: int, bins: int, gate: bool = True) -> None:
        super().__init__()
        self.bins = bins
        self.net = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
                                 nn.ReLU(inplace=True), nn.Conv2d(channels, bins + 1, 1))
        if gate:  # a parameter nothing reads would stall DistributedDataParallel
            self.raw_sharpness = nn.Parameter(torch.tensor(-2.0))  # λ = softplus(-2) = 0.127 at the start

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat)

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


def depth_bin_target(depth: torch.Tensor, bins: int, depth_max: float) -> torch.Tensor:
    """Class [...] long of camera z-depths [...] m: the bin floor(d / Δ), and `bins` ("nothing in the
    grid") where d is inf or ≥ depth_max."""
    step = depth_max / bins
    b = torch.floor(depth.clamp(min=0.0, max=depth_max) / step).long()
    return torch.where(torch.isfinite(depth) & (depth < depth_max), b.clamp(max=bins - 1), torch.full_like(b, bins))


def depth_loss(depth_logits: torch.Tensor, depth: torch.Tensor, depth_max: float) -> torch.Tensor:
    """Cross-entropy of depth logits [M, bins + 1, h, w] against camera z-depths [M, h, w] (inf: no hit)."""
    return F.cross_entropy(depth_logits, depth_bin_target(depth, depth_logits.shape[1] - 1, depth_max))
