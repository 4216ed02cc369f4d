"""Image backbone: a ResNet written in the project (torchvision layout and parameter names, so a
local torchvision/ImageNet checkpoint loads) and an FPN at strides 8 … 64."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

FIRST_LEVEL_STRIDE = 8  # the FPN's first level by default (4: `MCOPConfig.first_stride`); each further level halves
# the resolution. The image heads (depth, image classes, line of sight) read the stride-8 level either way.
FIRST_STRIDES = (4, 8)  # the first levels an FPN here can start at (`MCOPConfig.first_stride`)


def _shortcut(in_ch: int, out_ch: int, stride: int, norm_layer: type[nn.Module]) -> nn.Module | None:
    """The projection of a residual block's input when its shape changes (torchvision's `downsample`)."""
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), norm_layer(out_ch))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, width: int, stride: int = 1, norm_layer: type[nn.Module] = nn.BatchNorm2d) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 3, stride, 1, bias=False)
        self.bn1 = norm_layer(width)
        self.conv2 = nn.Conv2d(width, out_ch, 3, 1, 1, bias=False)
        self.bn2 = norm_layer(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride, norm_layer)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int = 1, norm_layer: type[nn.Module] = nn.BatchNorm2d) -> None:
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = norm_layer(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = norm_layer(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = norm_layer(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride, norm_layer)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


RESNET_LAYERS = {18: (BasicBlock, (2, 2, 2, 2)), 34: (BasicBlock, (3, 4, 6, 3)), 50: (Bottleneck, (3, 4, 6, 3)),
                 101: (Bottleneck, (3, 4, 23, 3))}


class ResNet(nn.Module):
    """ResNet-{18, 34, 50, 101} with a configurable base width (64 = torchvision's); returns the
    feature maps of the stages from `first_stride` on: stages 2–4 (strides 8, 16, 32) at 8, stages
    1–4 (4, 8, 16, 32) at 4."""

    def __init__(self, depth: int = 18, base_width: int = 64, norm_layer: type[nn.Module] = nn.BatchNorm2d,
                 first_stride: int = FIRST_LEVEL_STRIDE) -> None:
        super().__init__()
        if depth not in RESNET_LAYERS:
            raise ValueError(f"ResNet depth must be one of {sorted(RESNET_LAYERS)}, got {depth}")
        if base_width < 8 or base_width % 8:
            raise ValueError(f"ResNet base_width must be a positive multiple of 8, got {base_width}")
        if first_stride not in FIRST_STRIDES:
            raise ValueError(f"ResNet first_stride must be 4 or 8, got {first_stride}")
        self.first = 0 if first_stride == 4 else 1  # the first returned stage (0: layer1, stride 4)
        block, counts = RESNET_LAYERS[depth]
        self.conv1 = nn.Conv2d(3, base_width, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(base_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_ch, self.out_channels = base_width, []
        for i, n in enumerate(counts):
            width = base_width * 2**i
            blocks = []
            for j in range(n):
                blocks.append(block(in_ch, width, stride=2 if (j == 0 and i > 0) else 1, norm_layer=norm_layer))
                in_ch = width * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(in_ch)
        self.out_channels = self.out_channels[self.first:]  # the returned stages
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))  # [B, w, H/4, W/4]
        c2 = self.layer1(x)  # stride 4
        c3 = self.layer2(c2)  # stride 8
        c4 = self.layer3(c3)  # stride 16
        c5 = self.layer4(c4)  # stride 32
        return [c2, c3, c4, c5][self.first:]

    def load_local_weights(self, path: str | Path) -> list[str]:
        """Load a local checkpoint (a state dict, or a dict with 'state_dict'/'model'), e.g. torchvision's
        ImageNet ResNet; the classifier is ignored. Returns the missing keys; raises ValueError on a
        missing file or a shape mismatch. Nothing is ever downloaded."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"backbone weights {p} not found (weights are only loaded from local files)")
        state = torch.load(p, map_location="cpu", weights_only=True)
        for key in ("state_dict", "model"):
            if isinstance(state, dict) and key in state and isinstance(state[key], dict):
                state = state[key]
        state = {k.removeprefix("backbone.").removeprefix("module."): v for k, v in state.items()
                 if not k.startswith("fc.")}
        own = self.state_dict()
        bad = [f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state.items()
               if k in own and v.shape != own[k].shape]
        if bad:
            raise ValueError(f"backbone weights {p} do not fit this ResNet: {'; '.join(bad[:3])}")
        result = self.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)
        return list(result.missing_keys)


class FPN(nn.Module):
    """Feature pyramid: lateral 1×1 convs, top-down sum, 3×3 output convs, and extra stride-2 levels
    from the last output, `levels` outputs in all (the paper's four: strides 8 … 64). Every input
    enters the top-down sum; only the first `levels` of them get an output conv, so that stage 4
    (stride 32) still reaches the levels at strides 4, 8 and 16 when the queries read those three."""

    def __init__(self, in_channels: Sequence[int], out_channels: int = 64, levels: int = 3) -> None:
        super().__init__()
        outputs = min(levels, len(in_channels))
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.output = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in range(outputs))
        self.extra = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, 2, 1) for _ in range(levels - outputs))

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        lat = [conv(f) for conv, f in zip(self.lateral, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        outs = [conv(x) for conv, x in zip(self.output, lat)]
        for conv in self.extra:
            outs.append(conv(F.relu(outs[-1])))
        return outs  # strides 8, 16, 32 (, 64, …) or 4, 8, 16 (, 32, …), each [B, out_channels, h, w]
