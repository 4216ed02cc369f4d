"""One UAV of the swarm, without transport (docs/ARCHITECTURE.md §5): encode a frame, ask the peers
for cells (`ask` → MREQ bytes), answer a peer's request (`answer` → MBEV bytes), read what came back
(`absorb`) and fuse. Only bytes cross between nodes, so the daemon (service/daemon.py, over HTTP)
and the in-process swarm (runtime/pipeline.py) run this same code; so does `mcop-edge profile`.

Errors are typed: `MessageError` (an undecodable message), `WrongModel` (another model's
fingerprint) and `WrongGrid` (another BEV grid). The service maps them to HTTP codes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import codec
from . import geometry as G
from .bev_warp import src_from_dst, warp_features
from .blob_size import VALUE_DTYPES
from .collab import aggregate, apply_budget, select
from .engine import Engine
from .manifest import Manifest


class NodeError(ValueError):
    """A peer's message this node cannot use."""


class MessageError(NodeError):
    """Malformed, truncated or corrupted bytes, or a blob addressed to another UAV."""


class WrongModel(NodeError):
    """The peer runs a model with another fingerprint: its BEV features are not comparable."""


class WrongGrid(NodeError):
    """The message describes another BEV grid than this model's."""


@dataclass(frozen=True)
class UavState:
    """What one UAV has after encoding a frame: kept on board (occ_feat) or offered to peers."""

    occ_feat: np.ndarray  # [C, Z', Y', X']
    bev_feat: np.ndarray  # [C_bev, Y', X']
    quality: np.ndarray  # [Y', X']
    support: np.ndarray  # bool [Y', X']
    request: np.ndarray  # bool [Y', X']
    world_from_ego: np.ndarray  # float64 [4, 4]


def encode_uav(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
               altitude: float) -> UavState:
    """The encoder and mask graphs on one UAV's images."""
    enc = engine.encode(images, ego_to_pixel)
    m = engine.mask(enc["bev_feat"], altitude)
    return UavState(enc["occ_feat"], enc["bev_feat"], m["quality"], m["support"], m["request"],
                    np.asarray(world_from_ego, dtype=np.float64))


@dataclass(frozen=True)
class NodeConfig:
    uav_id: int
    value_dtype: str = "fp16"  # of the blobs this node sends
    byte_budget: int | None = None  # asked of the peers per blob
    frame_tolerance_ms: float = 1000.0  # answer from a frame at most this far from the request's time

    def __post_init__(self) -> None:
        if not 0 <= self.uav_id < 65536:
            raise ValueError(f"uav_id must be in 0..65535, got {self.uav_id}")
        if self.value_dtype not in VALUE_DTYPES:
            raise ValueError(f"value_dtype must be one of {VALUE_DTYPES}, got {self.value_dtype!r}")


@dataclass(frozen=True)
class Frame:
    """One encoded frame of this UAV: its time, height and what the encoder and mask graphs gave."""

    time_us: int
    state: UavState
    altitude: float  # m above the world's z = 0

    @property
    def position(self) -> tuple[float, float, float]:
        """The UAV in the world frame (ENU m): above the ego grid's origin."""
        W = self.state.world_from_ego
        return float(W[0, 3]), float(W[1, 3]), self.altitude

    @property
    def yaw(self) -> float:
        """Heading of the ego grid's x axis, rad counter-clockwise from east."""
        R = self.state.world_from_ego
        return math.atan2(R[1, 0], R[0, 0])


@dataclass(frozen=True)
class BlobReport:
    """What one peer's blob gave: the sender and cells, or why it was not used."""

    bytes: int
    sender: int | None = None
    cells: int = 0
    error: str = ""


@dataclass(frozen=True)
class Absorbed:
    """The peers' blobs aggregated in the ego grid: the fusion graph's `received` and mask."""

    received: np.ndarray  # float32 [C_bev, Y', X']
    mask: np.ndarray  # bool [Y', X']
    cells: tuple[np.ndarray, ...]  # bool [Y', X'] per usable blob, in arrival order
    reports: tuple[BlobReport, ...]  # one per blob given, in order

    @property
    def bytes_used(self) -> int:
        return sum(r.bytes for r in self.reports if not r.error)


class Node:
    def __init__(self, engine: Engine, cfg: NodeConfig) -> None:
        self.engine, self.cfg = engine, cfg
        self.manifest: Manifest = engine.manifest

    def encode(self, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray, altitude: float,
               time_us: int) -> Frame:
        """images uint8 [N, H, W, 3] at the model size, ego_to_pixel [N, 4, 4], world_from_ego [4, 4]."""
        return Frame(time_us, encode_uav(self.engine, images, ego_to_pixel, world_from_ego, altitude), float(altitude))

    def ask(self, frame: Frame) -> bytes:
        """The MREQ message asking the peers for the cells `frame` requests."""
        return codec.encode_request(self.cfg.uav_id, frame.time_us, frame.position, frame.yaw,
                                    self.manifest.fingerprint, frame.state.request, self.cfg.byte_budget)

    def read_request(self, message: bytes) -> codec.Request:
        """A peer's MREQ, checked against this model."""
        Y, X = self.manifest.bev.shape
        try:
            request = codec.decode_request(message, max_cells=Y * X)
        except codec.CodecError as e:
            raise MessageError(str(e)) from None
        if request.fingerprint != bytes.fromhex(self.manifest.fingerprint)[: codec.FINGERPRINT_BYTES]:
            raise WrongModel("the requester runs another model; BEV features are not comparable")
        if request.request.shape != (Y, X):
            raise WrongGrid(f"requested a {request.request.shape} grid; this model's is {(Y, X)}")
        return request

    def answer(self, frame: Frame | None, message: bytes) -> bytes | None:
        """The MBEV blob of `frame` for a peer's request message; None when `frame` is missing or
        further than `frame_tolerance_ms` from the request's time."""
        return self.reply(frame, self.read_request(message))

    def reply(self, frame: Frame | None, request: codec.Request) -> bytes | None:
        """`answer` for a request already read."""
        if frame is None or not self.close_in_time(frame.time_us, request.time_us):
            return None
        return self.blob(frame, request)

    def close_in_time(self, a_us: int, b_us: int) -> bool:
        return abs(a_us - b_us) <= self.cfg.frame_tolerance_ms * 1e3

    def blob(self, frame: Frame, request: codec.Request, value_dtype: str | None = None) -> bytes:
        """The MBEV blob of `frame` for a decoded request."""
        feats, cells = self.selection(frame, request, value_dtype)
        return self.pack(frame, request, feats, cells, value_dtype)

    def selection(self, frame: Frame, request: codec.Request,
                  value_dtype: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """This UAV's features warped into the requester's grid [C, Y, X] and the cells it sends
        bool [Y, X]: requested, supported here, within the request's byte budget."""
        state, geom = frame.state, self.manifest.bev
        A = src_from_dst(G.world_from_ego(np.array(request.position), request.yaw), state.world_from_ego)
        feats, cells = select(state.bev_feat, state.support, request.request, geom, A, self.manifest.quality.mode)
        if request.budget is not None:
            quality = warp_features(state.quality[None], geom, A)[0]
            cells = apply_budget(cells, quality, self.manifest.bev_channels, request.budget,
                                 value_dtype or self.cfg.value_dtype)
        return feats, cells

    def pack(self, frame: Frame, request: codec.Request, feats: np.ndarray, cells: np.ndarray,
             value_dtype: str | None = None) -> bytes:
        """The selection as MBEV bytes addressed to the requester."""
        return codec.encode_blob(feats * cells[None], cells, self.cfg.uav_id, request.ego, frame.time_us,
                                 value_dtype or self.cfg.value_dtype)

    def absorb(self, blobs: Sequence[bytes], frame: Frame | None = None,
               senders: Sequence[int | None] | None = None) -> Absorbed:
        """The peers' blobs → the masked mean of their features. A blob that does not decode, is
        for another grid, is addressed to another UAV, comes from another sender than `senders`
        expects (None: any), or, with `frame`, is for a frame further than `frame_tolerance_ms`
        from it, is left out and reported, not raised."""
        feats, cells, reports = [], [], []
        for i, data in enumerate(blobs):
            try:
                blob = read_blob(data, self.manifest, self.cfg.uav_id)
                expected = senders[i] if senders is not None else None
                if expected is not None and blob.sender != expected:
                    raise MessageError(f"blob is from UAV {blob.sender}; this peer is UAV {expected}")
                if frame is not None and not self.close_in_time(blob.time_us, frame.time_us):
                    raise MessageError(f"blob is for a frame {(blob.time_us - frame.time_us) / 1e3:+.0f} ms from the "
                                       "request's")
            except MessageError as e:
                reports.append(BlobReport(len(data), error=str(e)))
                continue
            feats.append(blob.dense())
            cells.append(blob.cells)
            reports.append(BlobReport(len(data), blob.sender, int(blob.cells.sum())))
        received, mask = aggregate(feats, cells, (self.manifest.bev_channels, *self.manifest.bev.shape))
        return Absorbed(received, mask, tuple(cells), tuple(reports))

    def alone(self) -> Absorbed:
        """Nothing received: the fusion graph then predicts from the ego's own features."""
        return self.absorb([])

    def fuse(self, frame: Frame, absorbed: Absorbed,
             outputs: tuple[str, ...] = ("labels", "confidence")) -> dict[str, np.ndarray]:
        return self.engine.fuse(frame.state.occ_feat, absorbed.received, absorbed.mask, outputs)


def read_blob(data: bytes, manifest: Manifest, receiver: int) -> codec.Blob:
    """A peer's blob, checked against this model's grid and addressed to `receiver`; MessageError if not."""
    C, (Y, X) = manifest.bev_channels, manifest.bev.shape
    try:
        blob = codec.decode_blob(data, max_cells=Y * X, expect=(C, Y, X))
    except codec.CodecError as e:
        raise MessageError(str(e)) from None
    if blob.receiver != receiver:
        raise MessageError(f"blob is addressed to UAV {blob.receiver}")
    return blob
