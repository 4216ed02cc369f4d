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
                 altitude: np.ndarray, value_dtype: str = "fp16",
                 time_us: int = 0) -> tuple[list[Node], list[Frame]]:
    """images [K, N, H, W, 3], ego_to_pixel [K, N, 4, 4], world_from_ego [K, 4, 4], altitude [K] →
    one node per UAV (UAV k has id k + 1) and its encoded frame."""
    nodes = [Node(engine, NodeConfig(uav_id=k + 1, value_dtype=value_dtype)) for k in range(images.shape[0])]
    frames = [n.encode(images[k], ego_to_pixel[k], world_from_ego[k], float(altitude[k]), time_us)
              for k, n in enumerate(nodes)]
    return nodes, frames


def exchange(nodes: list[Node], frames: list[Frame], collaborate: bool = True) -> list[Absorbed]:
    """Every ego's request answered by every other UAV, as bytes; what each ego absorbed."""
    absorbed = []
    for k, ego in enumerate(nodes):
        message = ego.ask(frames[k])
        peers = [j for j in range(len(nodes)) if j != k] if collaborate else []
        blobs = [nodes[j].answer(frames[j], message) for j in peers]
        absorbed.append(ego.absorb(blobs, frames[k], [nodes[j].cfg.uav_id for j in peers]))
    return absorbed


def predict_swarm(engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, world_from_ego: np.ndarray,
                  altitude: np.ndarray, collaborate: bool = True, outputs: tuple[str, ...] = ("labels", "confidence"),
                  value_dtype: str = "fp16") -> list[dict[str, np.ndarray]]:
    """Per UAV the fusion outputs plus `cells` [K-1, Y', X'] (what each peer sent it)."""
    nodes, frames = encode_swarm(engine, images, ego_to_pixel, world_from_ego, altitude, value_dtype)
    results = []
    for node, frame, got in zip(nodes, frames, exchange(nodes, frames, collaborate)):
        out = node.fuse(frame, got, outputs)
        out["cells"] = np.array(got.cells, dtype=bool).reshape((len(got.cells),) + engine.manifest.bev.shape)
        results.append(out)
    return results
