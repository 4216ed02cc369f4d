"""A whole swarm's prediction on one machine with the exported graphs: one `Node` per UAV encodes
its frame, every ego asks its peers, each peer answers with a blob, the ego absorbs and fuses. The
same bytes as between daemons cross between the nodes (docs/ARCHITECTURE.md §5), so this chain is
what the export verifies against PyTorch and what a daemon's answer is tested against.
"""

from __future__ import annotations

import numpy as np

from .engine import Engine
from .node import Absorbed, Frame, Node, NodeConfig


def encode_swarm(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
                 altitude: np.ndarray, value_dtype: str = "fp16", time_us: int = 0,
                 byte_budget: int | None = None) -> tuple[list[Node], list[Frame]]:
    """images [K, N, H, W, 3], ego_to_pixel [K, N, 4, 4], world_from_ego [K, 4, 4], altitude [K] →
    one node per UAV (UAV k has id k + 1, asking its peers for at most `byte_budget` per blob) and
    its encoded frame."""
    nodes = [Node(engine, NodeConfig(uav_id=k + 1, value_dtype=value_dtype, byte_budget=byte_budget))
             for k in range(images.shape[0])]
    frames = [n.encode(images[k], ego_to_pixel[k], world_from_ego[k], float(altitude[k]), time_us)
              for k, n in enumerate(nodes)]
    return nodes, frames


def exchange(nodes: list[Node], frames: list[Frame], collaborate: bool = True,
             lost: np.ndarray | None = None) -> list[Absorbed]:
    """Every ego's request answered by every other UAV, as bytes; what each ego absorbed. `lost`
    bool [K, K] marks the (ego, peer) answers that never arrive."""
    absorbed = []
    for k, ego in enumerate(nodes):
        message = ego.ask(frames[k])
        peers = [j for j in range(len(nodes)) if j != k and (lost is None or not lost[k, j])] if collaborate else []
        blobs = [nodes[j].answer(frames[j], message) for j in peers]
        absorbed.append(ego.absorb(blobs, frames[k], [nodes[j].cfg.uav_id for j in peers]))
    return absorbed


def predict_swarm(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
                  altitude: np.ndarray, collaborate: bool = True, outputs: tuple[str, ...] = ("labels", "confidence"),
                  value_dtype: str = "fp16", byte_budget: int | None = None,
                  lost: np.ndarray | None = None) -> list[dict[str, np.ndarray]]:
    """Per UAV the fusion outputs plus `cells` [peers that answered, Y', X'] (what each sent it) and
    `blob_bytes` [peers that answered] (the size of each answer);
    `byte_budget` per blob and the `lost` answers (bool [K, K]) as on a real link."""
    nodes, frames = encode_swarm(engine, images, ego_to_pixel, world_from_ego, altitude, value_dtype,
                                 byte_budget=byte_budget)
    results = []
    for node, frame, got in zip(nodes, frames, exchange(nodes, frames, collaborate, lost)):
        out = node.fuse(frame, got, outputs)
        out["cells"] = np.array(got.cells, dtype=bool).reshape((len(got.cells),) + engine.manifest.bev.shape)
        out["blob_bytes"] = np.array([r.bytes for r in got.reports], dtype=np.int64)
        results.append(out)
    return results
