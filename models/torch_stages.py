"""The PyTorch stages of a checkpoint on the graphs' inputs, for `mcop-edge profile --compare-torch`:
the same frames through `MCOP.encode`, `MCOP.mask` and `MCOP.fuse` (eager, no_grad), numpy in."""

from __future__ import annotations

import numpy as np
import torch

from .checkpoint import load_model


class TorchStages:
    def __init__(self, checkpoint: str, threads: int = 0) -> None:
        if threads:
            torch.set_num_threads(threads)
        self.model, _ = load_model(checkpoint)
        self.model.eval()

    @torch.no_grad()
    def encoder(self, images: np.ndarray, ego_to_pixel: np.ndarray) -> dict:
        """images uint8 [N, H, W, 3], ego_to_pixel [N, 4, 4]."""
        return self.model.encode(torch.from_numpy(images)[None], torch.from_numpy(ego_to_pixel)[None])

    @torch.no_grad()
    def mask(self, bev_feat: np.ndarray, altitude: float) -> dict:
        return self.model.mask(torch.from_numpy(bev_feat)[None], torch.tensor([altitude], dtype=torch.float32))

    @torch.no_grad()
    def fusion(self, occ_feat: np.ndarray, received: np.ndarray, received_mask: np.ndarray) -> torch.Tensor:
        logits = self.model.fuse(torch.from_numpy(occ_feat)[None], torch.from_numpy(received)[None],
                                 torch.from_numpy(np.asarray(received_mask, dtype=bool))[None])
        return logits.argmax(1)
