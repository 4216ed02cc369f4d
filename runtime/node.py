"""The two halves of the exchange between UAVs, without transport: what a peer sends for a request
(`selection`, then the codec) and how the ego reads what arrived (`read_blob`). The daemon
(service/app.py) and `mcop-edge profile` both run these, so what is profiled is what is served.
"""

from __future__ import annotations

import numpy as np

from . import codec
from . import geometry as G
from .bev_warp import src_from_dst, warp_features
from .collab import apply_budget, select
from .manifest import Manifest
from .pipeline import UavState


def selection(state: UavState, request: codec.Request, manifest: Manifest,
              value_dtype: str = "fp16") -> tuple[np.ndarray, np.ndarray]:
    """The sender's features warped into the requester's grid [C, Y, X] and the cells it sends
    bool [Y, X]: requested, supported by the sender, within the request's byte budget."""
    A = src_from_dst(G.world_from_ego(np.array(request.position), request.yaw), state.world_from_ego)
    feats, cells = select(state.bev_feat, state.support, request.request, manifest.bev, A, manifest.quality.mode)
    if request.budget is not None:
        quality = warp_features(state.quality[None], manifest.bev, A)[0]
        cells = apply_budget(cells, quality, manifest.bev_channels, request.budget, value_dtype)
    return feats, cells


def answer(state: UavState, time_us: int, request: codec.Request, manifest: Manifest, sender: int,
           value_dtype: str = "fp16") -> bytes:
    """The MBEV blob a UAV sends for `request`, from its frame at `time_us`."""
    feats, cells = selection(state, request, manifest, value_dtype)
    return codec.encode_blob(feats * cells[None], cells, sender, request.ego, time_us, value_dtype)


def read_blob(data: bytes, manifest: Manifest, receiver: int) -> codec.Blob:
    """A peer's blob, checked against this model's grid and addressed to `receiver`; CodecError if not."""
    C, (Y, X) = manifest.bev_channels, manifest.bev.shape
    blob = codec.decode_blob(data, max_cells=Y * X, expect=(C, Y, X))
    if blob.receiver != receiver:
        raise codec.CodecError(f"blob is addressed to UAV {blob.receiver}")
    return blob
