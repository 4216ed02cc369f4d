"""bfloat16 autocast in training (`mcop-edge train --amp on`), and the regions that stay float32:
pixel and metre coordinates, whose products of ~1e4 would be off by pixels in bfloat16."""

from __future__ import annotations

import contextlib

import torch


def float32(device: torch.device):
    """A region with autocast off on `device` (nothing to turn off on devices autocast does not know, such as meta)."""
    if device.type in ("cpu", "cuda"):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()
