"""One UAV node (runtime/node.py) on the bundled graphs: the protocol's bytes, its typed errors, and
the in-process swarm written on top of it."""

from pathlib import Path

import numpy as np
import pytest

from mcop_edge.runtime import codec
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.node import MessageError, Node, NodeConfig, WrongGrid, WrongModel
from mcop_edge.runtime.pipeline import predict_swarm

MODELS = Path(__file__).resolve().parents[2] / "models" / "zoo" / "tiny"


@pytest.fixture(scope="module")
def engine():
    return Engine(MODELS, EngineOptions(intra_op_threads=1))


def _rig(engine, yaw: float, x: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random images, ego_to_pixel of the model's cameras looking 45° down, world_from_ego."""
    man = engine.manifest
    W, H = man.image_size
    rng = np.random.default_rng(int(x) + 7)
    images = rng.integers(0, 256, (man.num_cameras, H, W, 3), dtype=np.uint8)
    K = G.intrinsics(W, H, np.radians(80.0))
    cam_from_ego = G.invert_rigid(G.rigid(G.camera_mount(0.0, np.pi / 4), np.array([0.0, 0.0, 55.0])))
    e2p = np.array([G.ego_to_pixel(K, cam_from_ego)] * man.num_cameras, dtype=np.float32)
    return images, e2p, G.world_from_ego(np.array([x, 0.0, 55.0]), yaw)


@pytest.fixture(scope="module")
def pair(engine):
    """Two UAVs 20 m apart, one frame each at t = 5 s."""
    nodes = [Node(engine, NodeConfig(uav_id=k + 1)) for k in range(2)]
    frames = []
    for node, (yaw, x) in zip(nodes, ((0.0, 0.0), (0.5, 20.0))):
        images, e2p, wfe = _rig(engine, yaw, x)
        frames.append(node.encode(images, e2p, wfe, 55.0, 5_000_000))
    return nodes, frames


def test_a_request_is_answered_with_a_blob_the_ego_absorbs(pair):
    (ego, peer), (ego_frame, peer_frame) = pair
    message = ego.ask(ego_frame)
    request = codec.decode_request(message)
    assert request.ego == 1 and request.time_us == 5_000_000 and request.position == (0.0, 0.0, 55.0)
    assert np.array_equal(request.request, ego_frame.state.request)
    blob = peer.answer(peer_frame, message)
    decoded = codec.decode_blob(blob)
    assert (decoded.sender, decoded.receiver) == (2, 1) and decoded.cells.sum() > 0
    assert len(blob) == blob_bytes(int(decoded.cells.sum()), ego.manifest.bev_channels, decoded.cells.size)
    got = ego.absorb([blob])
    assert got.reports[0].error == "" and got.reports[0].cells == int(decoded.cells.sum()) == int(got.mask.sum())
    assert got.bytes_used == len(blob)
    assert not np.any(got.received[:, ~got.mask])  # zero outside the sent cells


def test_no_answer_without_a_fresh_frame(pair):
    (ego, peer), (ego_frame, peer_frame) = pair
    message = ego.ask(ego_frame)
    assert peer.answer(None, message) is None
    late = Node(peer.engine, NodeConfig(uav_id=2, frame_tolerance_ms=100.0))
    old = type(peer_frame)(ego_frame.time_us - 200_000, peer_frame.state, peer_frame.altitude)
    assert late.answer(old, message) is None and late.answer(peer_frame, message) is not None


def test_the_byte_budget_bounds_the_blob(pair):
    (ego, peer), (ego_frame, peer_frame) = pair
    full = peer.answer(peer_frame, ego.ask(ego_frame))
    budget = len(full) // 2
    thrifty = Node(ego.engine, NodeConfig(uav_id=1, byte_budget=budget))
    small = peer.answer(peer_frame, thrifty.ask(ego_frame))
    assert len(small) <= budget < len(full)


def test_typed_errors(pair):
    (ego, peer), (ego_frame, peer_frame) = pair
    message = ego.ask(ego_frame)
    with pytest.raises(MessageError, match="CRC32"):
        peer.answer(peer_frame, message[:-1] + bytes([message[-1] ^ 1]))
    with pytest.raises(MessageError, match="shorter than its header"):
        peer.answer(peer_frame, b"MREQ")
    other = codec.encode_request(1, 5_000_000, (0.0, 0.0, 55.0), 0.0, "ab" * 32, ego_frame.state.request)
    with pytest.raises(WrongModel):
        peer.answer(peer_frame, other)
    small = codec.encode_request(1, 5_000_000, (0.0, 0.0, 55.0), 0.0, ego.manifest.fingerprint, np.ones((8, 8), bool))
    with pytest.raises(WrongGrid, match=r"\(8, 8\)"):
        peer.answer(peer_frame, small)
    # a blob the ego cannot use is left out and reported; the good one still counts
    good = peer.answer(peer_frame, message)
    to_other = Node(ego.engine, NodeConfig(uav_id=3)).absorb([good])
    assert "addressed to UAV 1" in to_other.reports[0].error and not to_other.mask.any()
    mixed = ego.absorb([good[:-2], good])
    assert mixed.reports[0].error and not mixed.reports[1].error
    assert np.array_equal(mixed.mask, ego.absorb([good]).mask)


def test_predict_swarm_is_the_node_protocol(engine, pair):
    (ego, peer), (ego_frame, peer_frame) = pair
    rigs = [_rig(engine, 0.0, 0.0), _rig(engine, 0.5, 20.0)]
    images, e2p, wfe = (np.stack([r[i] for r in rigs]) for i in range(3))
    got = predict_swarm(engine, images, e2p, wfe, np.array([55.0, 55.0]))
    # predict_swarm's frames are at t = 0; the protocol does not depend on the time
    absorbed = ego.absorb([peer.answer(peer_frame, ego.ask(ego_frame))])
    expected = ego.fuse(ego_frame, absorbed)
    assert np.array_equal(got[0]["labels"], expected["labels"])
    assert np.array_equal(got[0]["cells"][0], absorbed.mask)
    alone = predict_swarm(engine, images, e2p, wfe, np.array([55.0, 55.0]), collaborate=False)
    assert np.array_equal(alone[0]["labels"], ego.fuse(ego_frame, ego.alone())["labels"])
    assert alone[0]["cells"].shape == (0, *engine.manifest.bev.shape)
