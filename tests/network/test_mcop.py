"""The composed network on a micro configuration: stages, collaboration, loss, checkpoints."""

import numpy as np
import pytest
import torch

from mcop_edge.models.checkpoint import CheckpointError, load_model, save_checkpoint
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.dmpg import DMPGConfig
from mcop_edge.models.network.losses import LossConfig, mcop_loss
from mcop_edge.models.network.mcop import MCOP, labels_xyz, planar_src_from_dst
from mcop_edge.runtime import bev_warp
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid

W, H = 64, 32


def micro(**kw):
    base = dict(image_size=(W, H), output_grid=EgoGrid((16, 16, 8), (6.25, 6.25, 3.2)), query_downsample=(2, 2, 4),
                backbone_width=8, embed_dims=16, num_heads=2, safe_layers=1, ffn_dims=32, bev_channels=4,
                lift_channels=8, fuse_channels=8, decoder_channels=8, head_hidden=16)
    base.update(kw)
    return network_config("tiny", **base)


def swarm_batch(K=3, seed=0):
    rng = np.random.default_rng(seed)
    Kmat = G.intrinsics(W, H, np.deg2rad(80))
    e2p, w_e, alt = [], [], []
    for _ in range(K):
        pos = np.array([rng.uniform(-10, 10), rng.uniform(-10, 10), 50.0])
        yaw = rng.uniform(-np.pi, np.pi)
        world_from_cam = G.rigid(G.body_attitude(yaw, 0, 0), pos) @ G.rigid(G.camera_mount(0, 0.8), np.zeros(3))
        cam_from_ego = G.invert_rigid(world_from_cam) @ G.world_from_ego(pos, yaw)
        e2p.append([G.ego_to_pixel(Kmat, cam_from_ego)])
        w_e.append(G.world_from_ego(pos, yaw))
        alt.append(50.0)
    return {"images": torch.from_numpy(rng.integers(0, 255, (1, K, 1, H, W, 3), dtype=np.uint8)),
            "ego_to_pixel": torch.tensor(np.array(e2p), dtype=torch.float32)[None],
            "world_from_ego": torch.tensor(np.array(w_e), dtype=torch.float32)[None],
            "altitude": torch.tensor(alt)[None],
            "semantics": torch.from_numpy(rng.integers(0, 7, (1, K, 16, 16, 8), dtype=np.uint8)),
            "mask_camera": torch.from_numpy(rng.random((1, K, 16, 16, 8)) < 0.3),
            "mask_swarm": torch.from_numpy(rng.random((1, K, 16, 16, 8)) < 0.7)}


@pytest.mark.parametrize("compress", ["aar", "avg", "conv", "none"])
def test_stages_shapes_per_compress_mode(compress):
    model = MCOP(micro(compress=compress)).eval()
    b = swarm_batch()
    enc = model.encode(b["images"][:, 0], b["ego_to_pixel"][:, 0])
    assert enc["occ_feat"].shape == (1, 16, 2, 8, 8)  # [B, C, Z', Y', X']
    assert enc["bev_feat"].shape == (1, model.aar.out_channels, 8, 8)
    m = model.mask(enc["bev_feat"], b["altitude"][:, 0])
    assert m["quality"].shape == (1, 8, 8) and torch.equal(m["request"], ~m["support"])
    logits = model.fuse(enc["occ_feat"], torch.zeros_like(enc["bev_feat"]), torch.zeros(1, 8, 8, dtype=torch.bool))
    assert logits.shape == (1, 7, 8, 16, 16) and labels_xyz(logits).shape == (1, 16, 16, 8)


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_preset_shapes_of_a_swarm_forward(preset):
    """Every preset's whole swarm forward, with shapes only (the meta device allocates no memory; the
    paper preset has 61 M parameters and a 250 × 250 × 64 output grid)."""
    cfg = network_config(preset)
    with torch.device("meta"):
        model = MCOP(cfg).eval()
    (W_, H_), (X, Y, Z), (Xq, Yq, Zq) = cfg.image_size, cfg.output_grid.shape, cfg.query_grid.shape
    B, K, N = 1, 2, cfg.num_cameras
    with torch.no_grad():
        out = model(torch.empty(B, K, N, H_, W_, 3, dtype=torch.uint8, device="meta"),
                    torch.empty(B, K, N, 4, 4, device="meta"), torch.empty(B, K, 4, 4, device="meta"),
                    torch.empty(B, K, device="meta"))
    assert out["logits"].shape == (B, K, cfg.num_classes, Z, Y, X)
    assert out["occupancy_logits"].shape == (B, K, Zq, Yq, Xq)
    assert out["transmitted"].shape == (B, K, cfg.bev_channels, Yq, Xq)


def test_zero_peers_run_and_collaboration_changes_the_prediction():
    torch.manual_seed(0)
    model = MCOP(micro(dmpg=DMPGConfig(mode="full"))).eval()
    b = swarm_batch()
    with torch.no_grad():
        alone = model(b["images"], b["ego_to_pixel"], b["world_from_ego"], b["altitude"], collaborate=False)
        together = model(b["images"], b["ego_to_pixel"], b["world_from_ego"], b["altitude"], collaborate=True)
    assert alone["transmitted"].shape[1] == 0 and together["transmitted"].shape[1] == 3 * 2
    assert together["transmitted_cells"].any()
    assert not torch.allclose(alone["logits"], together["logits"])


def test_a_cell_that_is_not_selected_contributes_nothing():
    torch.manual_seed(0)
    model = MCOP(micro()).eval()
    bev = torch.randn(1, 4, 8, 8)
    support = torch.zeros(1, 8, 8, dtype=torch.bool)
    support[0, 2:5, 3:6] = True
    A = torch.eye(3, dtype=torch.float32)[None]  # the peer at the ego's pose
    request = torch.ones(1, 8, 8, dtype=torch.bool)
    feats, cells = model.dmpg.select(bev, support, request, A)
    assert torch.equal(cells, support)
    bev2 = bev.clone()
    bev2[:, :, ~support[0]] = 1000.0  # change only cells the peer does not support
    feats2, _ = model.dmpg.select(bev2, support, request, A)
    assert torch.equal(feats, feats2)
    request[0, 3, 4] = False  # the ego does not ask for this one
    feats3, cells3 = model.dmpg.select(bev, support, request, A)
    assert not cells3[0, 3, 4] and torch.all(feats3[0, :, 3, 4] == 0)


def test_planar_transform_equals_the_runtime_one():
    b = swarm_batch(K=2, seed=3)
    w = b["world_from_ego"][0].double()
    got = planar_src_from_dst(w[:1], w[1:2])[0].numpy()
    assert np.allclose(got, bev_warp.src_from_dst(w[0].numpy(), w[1].numpy()), atol=1e-6)


def test_one_training_step_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = MCOP(micro(dmpg=DMPGConfig(mode="full")))
    b = swarm_batch()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    cfg = LossConfig()

    def loss():
        out = model(b["images"], b["ego_to_pixel"], b["world_from_ego"], b["altitude"], True)
        return mcop_loss(out, b["semantics"], b["mask_swarm"], b["mask_camera"], b["mask_swarm"], (2, 2, 4), cfg)

    model.train()
    first = loss()
    assert set(first) == {"loss", "seg", "com", "occupancy", "perception"} and first["com"] > 0
    for _ in range(5):
        opt.zero_grad()
        l = loss()["loss"]
        l.backward()
        opt.step()
    assert model.safe.queries.grad.abs().sum() > 0 and model.backbone.conv1.weight.grad.abs().sum() > 0
    assert loss()["loss"] < first["loss"]


@pytest.mark.parametrize("activation", ["softplus", "relu", "silu"])
def test_the_head_trains_in_checkpointed_chunks_to_the_function_and_gradients_of_the_whole(activation):
    from mcop_edge.models.network.cafi import TRAIN_CHUNK, OccupancyHead

    torch.manual_seed(0)
    head = OccupancyHead(8, 7, 32, activation)
    x = torch.randn(2, 8, 4, 16, 33, requires_grad=True)  # 4,224 voxels: two chunks, the second partial
    assert TRAIN_CHUNK < x[0, 0].numel() * 2 < 2 * TRAIN_CHUNK
    grad_out = torch.randn(2, 7, 4, 16, 33)
    results = []
    for training in (True, False):  # training: chunks with their hidden layer recomputed; eval: one pass
        head.train(training)
        x.grad = None
        head.zero_grad()
        y = head(x)
        (y * grad_out).sum().backward()
        results.append((y.detach(), [x.grad] + [p.grad for p in head.parameters()]))
    (chunked, chunked_grads), (whole, whole_grads) = results
    assert chunked.shape == (2, 7, 4, 16, 33)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-6)
    for a, b in zip(chunked_grads, whole_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_checkpoint_round_trip_and_errors(tmp_path):
    model = MCOP(micro(compress="conv"))
    save_checkpoint(tmp_path / "m.pt", model, step=3)
    loaded, state = load_model(tmp_path / "m.pt")
    assert state["step"] == 3 and loaded.cfg == model.cfg
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_model(tmp_path / "bad.pt")
    torch.save({"format": "other/9"}, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match="format 'other/9'"):
        load_model(tmp_path / "old.pt")
    state = torch.load(tmp_path / "m.pt", weights_only=False)
    del state["config"]["first_stride"]  # a checkpoint from before the field: the pyramid from stride 8
    del state["config"]["head_activation"]  # and the paper's softplus head
    torch.save(state, tmp_path / "before.pt")
    before = load_model(tmp_path / "before.pt")[0]
    assert before.cfg.first_stride == 8 and before.cfg.head_activation == "softplus"
    assert isinstance(before.head.mlp[1], torch.nn.Softplus)


@pytest.mark.parametrize("kw,message", [({"embed_dims": 30, "num_heads": 4}, "divisible by num_heads"),
                                        ({"compress": "zip"}, "unknown compress mode"),
                                        ({"query_downsample": (3, 2, 4)}, "not divisible"),
                                        ({"first_stride": 2}, "first_stride must be one of"),
                                        ({"head_activation": "gelu"}, "unknown head_activation 'gelu'")])
def test_bad_configs_raise_value_error(kw, message):
    with pytest.raises(ValueError, match=message):
        micro(**kw)
