"""Auxiliary image-plane semantics (training only): per stride-8 pixel, the class of the first
occupied label voxel along its ray, or "nothing in the grid" (the FREE id).

The backbone starts from random weights (no pretrained checkpoint can be downloaded here), and the
only gradient it gets otherwise has come a long way: through the voxel queries' attention, the 3-D
decoder and the head. A dense per-pixel class target, from the same ray cast as the depth target
(models/data/image_targets.py), tells it directly which pixels are vehicles, roofs or road. The
head is not part of the exported graphs: `encode` returns its logits, and the export keeps only
`occ_feat` and `bev_feat`.
"""

from __future__ import annotations

import torch
from torch import nn


class ImageClassHead(nn.Module):
    """Stride-8 FPN map [B·N, C, h, w] → class logits [B·N, classes, h, w] (FREE: nothing in the grid)."""

    def __init__(self, channels: int, num_classes: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
                                 nn.ReLU(inplace=True), nn.Conv2d(channels, num_classes, 1))

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        return self.net(feat)
