"""The three deployable graphs as torch modules with the inputs and outputs of docs/ARCHITECTURE.md §4: one UAV,
no batch axis, uint8 images in, uint8 labels out. Each wraps one stage of `MCOP`, so the exported
graph is the very code the training forward composes.
"""

from __future__ import annotations

import torch
from torch import nn

from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime.manifest import TensorSpec


class EncoderGraph(nn.Module):
    """images uint8 [N, H, W, 3] RGB, ego_to_pixel float32 [N, 4, 4] → occ_feat [C, Z', Y', X'],
    bev_feat [C_bev, Y', X']."""

    def __init__(self, model: MCOP) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, ego_to_pixel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.model.encode(images[None], ego_to_pixel[None])
        return out["occ_feat"][0], out["bev_feat"][0]


class MaskGraph(nn.Module):
    """bev_feat [C_bev, Y', X'], altitude float32 [1] (m) → quality float32 [Y', X'], support and
    request uint8 [Y', X'] (0/1). The grid's distance map and ξ are constants of the graph."""

    def __init__(self, model: MCOP) -> None:
        super().__init__()
        self.model = model

    def forward(self, bev_feat: torch.Tensor, altitude: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model.mask(bev_feat[None], altitude)
        return out["quality"][0], out["support"][0].to(torch.uint8), out["request"][0].to(torch.uint8)


class FusionGraph(nn.Module):
    """occ_feat [C, Z', Y', X'], received [C_bev, Y', X'], received_mask uint8 [Y', X'] → labels
    uint8 [X, Y, Z], confidence float32 [X, Y, Z] (softmax probability of the label), logits
    float32 [classes, Z, Y, X].

    onnxruntime runs every node of a graph whatever outputs a caller asks for, so the outputs are
    made where they are cheap: the label and its confidence reduce over the classes of the head's
    own layout, and only those two small volumes are transposed; the logits stay in the head's
    layout (a Transpose of them to [X, Y, Z, classes] took about 9 % of its kernel time)."""

    def __init__(self, model: MCOP) -> None:
        super().__init__()
        self.model = model

    def forward(self, occ_feat: torch.Tensor, received: torch.Tensor,
                received_mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        logits = self.model.fuse(occ_feat[None], received[None], received_mask[None] > 0)[0]  # [classes, Z, Y, X]
        top, labels = logits.max(0)  # [Z, Y, X]
        confidence = 1.0 / torch.exp(logits - top).sum(0)  # the label's softmax probability [Z, Y, X]
        return labels.to(torch.uint8).permute(2, 1, 0), confidence.permute(2, 1, 0), logits


def graph_io(model: MCOP) -> dict[str, tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]]:
    """(inputs, outputs) of each graph for `model`'s configuration, in the graphs' order."""
    cfg = model.cfg
    W, H = cfg.image_size
    N = cfg.num_cameras
    X, Y, Z = cfg.output_grid.shape
    Xq, Yq, Zq = cfg.query_grid.shape
    C, Cb, K = cfg.embed_dims, model.aar.out_channels, cfg.num_classes
    occ = TensorSpec("occ_feat", "float32", (C, Zq, Yq, Xq))
    bev = TensorSpec("bev_feat", "float32", (Cb, Yq, Xq))
    return {
        "encoder": ((TensorSpec("images", "uint8", (N, H, W, 3)), TensorSpec("ego_to_pixel", "float32", (N, 4, 4))),
                    (occ, bev)),
        "mask": ((bev, TensorSpec("altitude", "float32", (1,))),
                 (TensorSpec("quality", "float32", (Yq, Xq)), TensorSpec("support", "uint8", (Yq, Xq)),
                  TensorSpec("request", "uint8", (Yq, Xq)))),
        "fusion": ((occ, TensorSpec("received", "float32", (Cb, Yq, Xq)),
                    TensorSpec("received_mask", "uint8", (Yq, Xq))),
                   (TensorSpec("labels", "uint8", (X, Y, Z)), TensorSpec("confidence", "float32", (X, Y, Z)),
                    TensorSpec("logits", "float32", (K, Z, Y, X)))),
    }


GRAPH_MODULES = {"encoder": EncoderGraph, "mask": MaskGraph, "fusion": FusionGraph}
