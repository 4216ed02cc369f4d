"""Depth-aware Voxel-Image Attention (models/network/depth.py) and its targets from the labels
(models/data/image_targets.py): hand-computed values, the ray cast against the generator's own
visibility on a generated scene, and the runtime form and ONNX graph of a model with a depth head."""

import math

import numpy as np
import pytest
import torch

from mcop_edge.export.runtime_forms import runtime_form
from mcop_edge.models.data.image_targets import cell_centres, feature_cells, first_hit
from mcop_edge.models.data.reader import SynthDataset
from mcop_edge.models.network.backbone import FIRST_LEVEL_STRIDE, FPN, ResNet
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.depth import (
    anchor_depth_weight,
    bin_interpolation,
    depth_bin_target,
    depth_loss,
    depth_prior,
    first_hit_height,
    ground_mixed_logits,
    ground_plane_depth,
    known_depth_logits,
)
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.models.network.safe import project_anchors
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import BUILDING, FREE, GROUND
from mcop_edge.runtime.grid import EgoGrid


def test_bin_interpolation_is_linear_between_centres_and_clamped():
    # 4 bins of 10 m: centres 5, 15, 25, 35
    w = bin_interpolation(torch.tensor([5.0, 15.0, 17.5, 20.0, 0.0, 100.0]), 4, 40.0)
    expected = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0.75, 0.25, 0], [0, 0.5, 0.5, 0], [1, 0, 0, 0], [0, 0, 0, 1]]
    assert torch.allclose(w, torch.tensor(expected, dtype=torch.float32))


def test_depth_bin_target_and_loss_by_hand():
    d = torch.tensor([0.0, 9.99, 10.0, 39.9, 40.0, 55.0, math.inf])
    assert depth_bin_target(d, 4, 40.0).tolist() == [0, 0, 1, 3, 4, 4, 4]
    logits = torch.log(torch.tensor([0.1, 0.2, 0.3, 0.3, 0.1])).view(1, 5, 1, 1).expand(1, 5, 1, 2)
    got = depth_loss(logits, torch.tensor([[[25.0, math.inf]]]), 40.0)
    assert float(got) == pytest.approx(-(math.log(0.3) + math.log(0.1)) / 2, rel=1e-6)


def test_anchor_weight_is_one_on_the_seen_depth_and_zero_elsewhere():
    bins, depth_max = 4, 40.0
    sharp = torch.full((1, bins + 1, 2, 2), -30.0)
    sharp[:, 2] = 30.0  # every pixel sees the bin of 20–30 m
    uv = torch.tensor([0.3, 0.6]).expand(1, 1, 3, 1, 2).clone()  # [B, N, Q, A, 2]
    depth = torch.tensor([25.0, 5.0, 20.0]).view(1, 1, 3, 1)
    w = anchor_depth_weight(sharp, uv, depth, depth_max)[0, 0, :, 0]
    assert w.tolist() == pytest.approx([1.0, 0.0, 0.5], abs=1e-6)  # 20 m is half-way between centres 15 and 25
    uniform = torch.zeros(1, bins + 1, 2, 2)
    assert anchor_depth_weight(uniform, uv, depth, depth_max).flatten().tolist() == pytest.approx([1.0] * 3)
    nothing = torch.full((1, bins + 1, 2, 2), -30.0)
    nothing[:, bins] = 30.0  # the pixel sees nothing inside the grid: no anchor gets its features
    assert anchor_depth_weight(nothing, uv, depth, depth_max).abs().max() < 1e-5
    # the learned sharpness λ: (P / peak)^λ, so λ = 0 is the attention without depth
    assert anchor_depth_weight(sharp, uv, depth, depth_max, 0.0).flatten().tolist() == pytest.approx([1.0] * 3)
    half = anchor_depth_weight(sharp, uv, depth, depth_max, 0.5)[0, 0, :, 0]
    assert half.tolist() == pytest.approx([1.0, 1e-3, 0.5 ** 0.5], abs=1e-6)  # 1e-6 floor ^ 0.5


def test_known_depth_logits_by_hand_and_the_gate_they_give():
    bins, depth_max, spill = 4, 40.0, 0.02
    d = torch.tensor([[[0.0, 9.99, 10.0], [39.9, 40.0, math.inf]]])  # [1, 2, 3] m
    logits = known_depth_logits(d, bins, depth_max, spill)
    assert logits.shape == (1, 5, 2, 3)
    assert logits.argmax(1).tolist() == [[[0, 0, 1], [3, 4, 4]]]  # past depth_max and inf: "nothing in the grid"
    p = logits.exp()  # already normalised: 1 - spill in the bin, spill / bins in each other class
    assert p.sum(1).flatten().tolist() == pytest.approx([1.0] * 6)
    assert float(p[0, 1, 0, 2]) == pytest.approx(0.98) and float(p[0, 0, 0, 2]) == pytest.approx(0.005)
    # as the gate: an anchor on the known surface gets all of its features, one in front of it (spill / bins)
    # / (1 - spill) of them at λ = 1
    known = known_depth_logits(torch.full((1, 2, 2), 25.0), bins, depth_max, spill)  # every pixel: bin 20–30 m
    uv = torch.tensor([0.3, 0.6]).expand(1, 1, 2, 1, 2).clone()
    w = anchor_depth_weight(known, uv, torch.tensor([25.0, 5.0]).view(1, 1, 2, 1), depth_max)[0, 0, :, 0]
    assert w.tolist() == pytest.approx([1.0, 0.005 / 0.98], rel=1e-5)


def test_known_depth_replaces_the_depth_head_in_the_gate():
    """`MCOP.encode(known_depth=…)`: the features follow the known depth, not the head; a model without the
    gate refuses it."""
    model = _depth_model()
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    near, far = torch.full((1, 1, 16, 32), 30.0), torch.full((1, 1, 16, 32), 90.0)
    with torch.no_grad():
        own, a = model.encode(images, _rig(1)), model.encode(images, _rig(1), near)
        b = model.encode(images, _rig(1), far)
        torch.nn.init.normal_(model.depth.net[3].weight, std=5.0)  # another depth head: the known gate is unmoved
        c = model.encode(images, _rig(1), near)
    assert float((a["occ_feat"] - b["occ_feat"]).abs().max()) > 1e-2
    assert float((a["occ_feat"] - own["occ_feat"]).abs().max()) > 1e-2
    assert torch.allclose(a["occ_feat"], c["occ_feat"], atol=1e-6)
    plain = MCOP(network_config("tiny", depth_bins=16, depth_attention=False))
    with pytest.raises(ValueError, match="needs depth_bins > 0 and depth_attention"):
        plain.encode(images, _rig(1), near)


def test_eval_gates_with_the_first_hits_of_the_frames_labels(tiny_bench):
    """`evaluate.encode_frame(depth_oracle=True)` gives the encoder each camera's first hits from the labels,
    the same targets the training loader makes."""
    from mcop_edge.models.evaluate import encode_frame

    model = _depth_model()
    f = SynthDataset(tiny_bench["out"], split="train")[0]
    cells = feature_cells((256, 128), FIRST_LEVEL_STRIDE)
    known = torch.from_numpy(np.asarray([[first_hit(f.semantics[k], f.grid, f.ego_to_pixel[k, c], cells,
                                                    FIRST_LEVEL_STRIDE, model.cfg.depth_max)[0]
                                          for c in range(f.num_cameras)] for k in range(f.num_uavs)], np.float32))
    assert torch.isfinite(known).any() and not torch.isfinite(known).all()
    with torch.no_grad():
        enc, _, _ = encode_frame(model, f, depth_oracle=True)
        own, _, _ = encode_frame(model, f)
        ref = model.encode(torch.from_numpy(f.images), torch.from_numpy(f.ego_to_pixel).float(), known)
    assert torch.allclose(enc["occ_feat"][0], ref["occ_feat"], atol=1e-6)
    assert float((enc["occ_feat"] - own["occ_feat"]).abs().max()) > 1e-2


def test_the_depth_head_starts_with_a_gentle_gate():
    from mcop_edge.models.network.depth import DepthHead

    head = DepthHead(8, 4)
    assert float(head.sharpness.detach()) == pytest.approx(math.log1p(math.exp(-2.0)))  # 0.127


def test_first_hit_of_a_camera_looking_down_on_a_slab_and_a_box():
    grid = EgoGrid((20, 20, 10), (1.0, 1.0, 1.0))  # x, y in [-10, 10], z in [0, 10]
    sem = np.full(grid.shape, FREE, np.uint8)
    sem[:, :, 0] = 1  # ground: its top face at z = 1
    sem[12:14, 8:12, :4] = 2  # a building 4 m high at x in [2, 4], y in [-2, 2]
    K = G.intrinsics(8, 8, math.radians(30.0))  # the cell centres' rays meet the ground within ±2.7 m
    ego_from_cam = G.rigid(G.camera_mount(0.0, math.radians(90.0)), np.array([0.0, 0.0, 21.0]))
    e2p = G.ego_to_pixel(K, G.invert_rigid(ego_from_cam))
    depth, cls = first_hit(sem, grid, e2p, (2, 2), 4, 60.0, step=0.05)
    # straight down from 21 m, the z-depth of the ground's top (z = 1) is 20 m
    u, v = cell_centres((2, 2), 4)
    assert u.tolist() == [1.5, 5.5, 1.5, 5.5] and v.tolist() == [1.5, 1.5, 5.5, 5.5]
    assert depth.min() >= 20.0 and depth.max() <= 20.05 and (cls == 1).all()
    # a camera 10 m above the building's roof, looking straight down on it: 10 m to the roof
    ego_from_cam = G.rigid(G.camera_mount(0.0, math.radians(90.0)), np.array([3.0, 0.0, 14.0]))
    depth, cls = first_hit(sem, grid, G.ego_to_pixel(G.intrinsics(4, 4, math.radians(10.0)),
                                                     G.invert_rigid(ego_from_cam)), (1, 1), 4, 60.0, step=0.05)
    assert 10.0 <= depth[0, 0] <= 10.05 and cls[0, 0] == 2
    # looking up: nothing
    ego_from_cam = G.rigid(G.camera_mount(0.0, math.radians(-90.0)), np.array([0.0, 0.0, 5.0]))
    depth, cls = first_hit(sem, grid, G.ego_to_pixel(K, G.invert_rigid(ego_from_cam)), (2, 2), 4, 60.0)
    assert np.isinf(depth).all() and (cls == FREE).all()


def test_ground_plane_depth_by_hand():
    """Straight down from 21 m onto a ground layer 1 m thick: 20 m; looking up, or at the ground outside the
    grid's footprint: −1."""
    grid = EgoGrid((20, 20, 10), (1.0, 1.0, 1.0))  # x, y in [-10, 10]; the ground's top at z = 1
    K = G.intrinsics(8, 8, math.radians(30.0))

    def seen(yaw_deg, pitch_deg, xyz):
        cam = G.rigid(G.camera_mount(math.radians(yaw_deg), math.radians(pitch_deg)), np.array(xyz, float))
        e2p = torch.tensor(G.ego_to_pixel(K, G.invert_rigid(cam)), dtype=torch.float32)[None]
        return ground_plane_depth(e2p, (2, 2), 4, grid)[0]

    assert seen(0, 90, [0, 0, 21]).flatten().tolist() == pytest.approx([20.0] * 4, abs=1e-4)
    assert (seen(0, -90, [0, 0, 5]) == -1).all()
    assert (seen(0, 90, [30, 0, 21]) == -1).all()  # under the camera, but 20 m past the grid's edge
    # level, 1 m above the plane: the top row (v = 1.5) looks above the horizon; the bottom row (v = 5.5) looks
    # 2 pixels below the centre row (3.5), so it meets the plane at camera z = 1 m · f / 2 (7.46 m, inside)
    f = 4.0 / math.tan(math.radians(15.0))
    assert seen(0, 0, [0, 0, 2]).flatten().tolist() == pytest.approx([-1.0, -1.0, f / 2, f / 2], abs=1e-4)


def test_ground_plane_depth_is_the_first_hit_of_an_empty_world():
    """On an oblique camera over a grid with nothing but its ground layer, the plane's depth is the ray march's
    first hit (`first_hit` samples every `step` m, so it is at most one step further), and both agree on
    which cells see the ground inside the grid."""
    grid = EgoGrid((64, 64, 8), (1.5625, 1.5625, 1.6))  # the tiny preset's 100 m footprint
    sem = np.full(grid.shape, FREE, np.uint8)
    sem[:, :, 0] = 1
    e2p = _rig(1)[0, 0].numpy().astype(np.float64)
    march, _ = first_hit(sem, grid, e2p, (16, 32), 8, 120.0, step=0.05)
    plane = ground_plane_depth(torch.from_numpy(e2p)[None], (16, 32), 8, grid)[0].numpy()
    hit = np.isfinite(march)
    assert 0.2 < hit.mean() < 0.9  # the footprint's edge is in view: both kinds of cell are tested
    assert ((plane > 0) != hit).sum() <= 2  # at most a ray grazing the footprint's edge between two samples
    both = hit & (plane > 0)
    assert np.all(march[both] - plane[both] >= -1e-3) and np.all(march[both] - plane[both] <= 0.05 + 1e-3)


def test_depth_prior_by_hand():
    # 4 bins of 10 m: centres 5, 15, 25, 35; the last class is "nothing in the grid"
    d = torch.tensor([[[5.0, 20.0, 2.0], [-1.0, 40.0, 39.0]]])  # [1, 2, 3] m
    p = depth_prior(d, 4, 40.0)
    assert p.shape == (1, 5, 2, 3)
    assert p[0, :, 0, 0].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert p[0, :, 0, 1].tolist() == pytest.approx([0.0, 0.5, 0.5, 0.0, 0.0])
    assert p[0, :, 0, 2].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]  # clamped to the first centre
    assert p[0, :, 1, 0].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]  # no ground in the grid
    assert p[0, :, 1, 1].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]  # at depth_max: past it
    assert p[0, :, 1, 2].tolist() == [0.0, 0.0, 0.0, 1.0, 0.0]
    assert p.sum(1).flatten().tolist() == pytest.approx([1.0] * 6)


def _prior_model() -> MCOP:
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", depth_bins=16, depth_prior=True)).eval()
    torch.nn.init.constant_(model.depth.raw_sharpness, 0.5)
    return model


def test_the_depth_head_reads_the_ground_plane_of_the_calibration():
    """With depth_prior, the depth logits follow the camera's pose (the image is the same); without, they do not.
    The head refuses a prior it was not built for, and the config one without depth bins."""
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    K = G.intrinsics(256, 128, math.radians(80.0))
    higher = torch.tensor(G.ego_to_pixel(K, G.invert_rigid(G.rigid(G.camera_mount(0.0, math.radians(50.0)),
                                                                  np.array([0.0, 0.0, 75.0])))),
                          dtype=torch.float32)[None, None]
    with torch.no_grad():
        a, b = (_prior_model().encode(images, e2p)["depth_logits"] for e2p in (_rig(1), higher))
        plain = MCOP(network_config("tiny", depth_bins=16)).eval()
        c, d = (plain.encode(images, e2p)["depth_logits"] for e2p in (_rig(1), higher))
    assert float((a - b).abs().max()) > 1e-2
    assert torch.equal(c, d)
    assert _prior_model().depth.net[0].in_channels == 64 + 17
    with pytest.raises(ValueError, match="has no ground-plane prior"):
        plain.depth(torch.zeros(1, 64, 16, 32), torch.zeros(1, 17, 16, 32))
    with pytest.raises(ValueError, match="it needs depth_bins > 0"):
        network_config("tiny", depth_prior=True)


def test_exported_encoder_of_a_depth_prior_model_runs_in_onnxruntime(tmp_path):
    model = _prior_model()
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    assert _runtime_form_error(model, images, _rig(1)) < 1e-5
    assert _exported_encoder_error(model, tmp_path / "encoder.onnx") < 1e-4


def test_ground_mixed_logits_by_hand():
    prior = torch.tensor([0.0, 0.5, 0.5, 0.0]).view(1, 4, 1, 1).expand(1, 4, 1, 3)  # 3 bins + nothing
    head = torch.log(torch.tensor([0.1, 0.2, 0.3, 0.4])).view(1, 4, 1, 1).expand(1, 4, 1, 3)
    classes = torch.full((1, 7, 1, 3), -30.0)
    classes[0, GROUND, 0, 0] = classes[0, BUILDING, 0, 1] = 0.0  # pixel 0 ground, 1 building, 2 half road, half free
    classes[0, 5, 0, 2] = classes[0, FREE, 0, 2] = 0.0
    p = ground_mixed_logits(head, prior, classes).exp()[0, :, 0]  # [4, 3]
    assert p[:, 0].tolist() == pytest.approx([1e-6, 0.5, 0.5, 1e-6], abs=1e-7)
    assert p[:, 1].tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4], abs=1e-6)
    assert p[:, 2].tolist() == pytest.approx([1e-6, 0.5, 0.5, 1e-6], abs=1e-7)  # road and nothing count as ground


def test_the_ground_gate_takes_the_plane_where_the_image_heads_see_ground():
    """--ground-gate on: on the pixels the image class head calls ground, the features do not depend on the depth
    head (the plane stands in); on the pixels it calls building, they do."""
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", depth_bins=16, image_classes=True, ground_gate=True)).eval()
    torch.nn.init.constant_(model.depth.raw_sharpness, 0.5)
    last = model.image_classes.net[3]
    torch.nn.init.zeros_(last.weight)
    feats = {}
    for seen in (GROUND, BUILDING):
        with torch.no_grad():
            last.bias.fill_(-20.0)
            last.bias[seen] = 20.0
            torch.nn.init.normal_(model.depth.net[3].weight, std=1.0)
            a = model.encode(images, _rig(1))["occ_feat"]
            torch.nn.init.normal_(model.depth.net[3].weight, std=5.0)  # another depth head
            feats[seen] = (a, model.encode(images, _rig(1))["occ_feat"])
    assert torch.allclose(*feats[GROUND], atol=1e-5)
    assert float((feats[BUILDING][0] - feats[BUILDING][1]).abs().max()) > 1e-2
    assert float((feats[GROUND][0] - feats[BUILDING][0]).abs().max()) > 1e-2
    with pytest.raises(ValueError, match="it needs depth_bins > 0, depth_attention and image_classes"):
        network_config("tiny", depth_bins=16, ground_gate=True)


def test_exported_encoder_of_a_ground_gate_model_runs_in_onnxruntime(tmp_path):
    import onnx

    torch.manual_seed(0)
    model = MCOP(network_config("tiny", depth_bins=16, image_classes=True, ground_gate=True)).eval()
    torch.nn.init.normal_(model.depth.net[3].weight, std=1.0)
    torch.nn.init.constant_(model.depth.raw_sharpness, 0.5)
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    assert _runtime_form_error(model, images, _rig(1)) < 1e-5
    assert _exported_encoder_error(model, tmp_path / "encoder.onnx") < 1e-4
    names = [i.name for i in onnx.load(str(tmp_path / "encoder.onnx")).graph.initializer]
    assert any("image_classes" in n for n in names)  # the gate reads the image class head on the drone


def march_every_sample(semantics, grid, ego_to_pixel, cells_hw, stride, depth_max, step):
    """The first hit by brute force: every sample of every ray, [step, depth_max) in steps of `step`."""
    inv = np.linalg.inv(ego_to_pixel)
    u, v = cell_centres(cells_hw, stride)
    dirs = (inv[:3, :3] @ np.stack([u, v, np.ones_like(u)])).T
    t = np.arange(step, depth_max, step)
    idx, inside = grid.index_of(inv[:3, 3] + t[None, :, None] * dirs[:, None, :])
    label = semantics[tuple(np.where(inside[..., None], idx, 0).transpose(2, 0, 1))]
    occupied = inside & (label != FREE)
    hit, at = occupied.any(1), occupied.argmax(1)
    depth = np.where(hit, t[at], np.inf).astype(np.float32)
    cls = np.where(hit, label[np.arange(len(u)), at], FREE).astype(np.uint8)
    return depth.reshape(cells_hw), cls.reshape(cells_hw)


def test_first_hit_takes_the_samples_a_march_of_the_whole_ray_takes(tiny_bench):
    """The box clipping and the early stop change which samples are computed, never the answer:
    on a generated scene, for every UAV, with a camera inside the grid and one parallel to an axis."""
    f = SynthDataset(tiny_bench["out"], split="train")[0]
    H, W = f.images.shape[2:4]
    cells, step = feature_cells((W, H), FIRST_LEVEL_STRIDE), 0.25 * min(f.grid.voxel_size)
    cameras = [(f.semantics[k], f.ego_to_pixel[k, 0]) for k in range(f.num_uavs)]
    K = f.intrinsics[0, 0]
    inside = G.rigid(G.camera_mount(0.0, math.radians(10.0)), np.array([0.0, 0.0, 8.0]))  # 8 m up, inside the box
    level = G.rigid(G.camera_mount(0.0, 0.0), np.array([0.0, 0.0, 30.0]))  # horizontal, above the box
    cameras += [(f.semantics[0], G.ego_to_pixel(K, G.invert_rigid(m))) for m in (inside, level)]
    hits = []
    for sem, e2p in cameras:
        depth, cls = first_hit(sem, f.grid, e2p, cells, FIRST_LEVEL_STRIDE, 120.0)
        ref_depth, ref_cls = march_every_sample(sem, f.grid, e2p, cells, FIRST_LEVEL_STRIDE, 120.0, step)
        assert np.array_equal(depth, ref_depth) and np.array_equal(cls, ref_cls)
        hits.append(np.isfinite(depth).mean())
    assert all(0.0 < h < 1.0 for h in hits), hits  # every camera has rays that hit and rays that miss


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("first_stride", [8, 4])
def test_feature_cells_are_the_stride_8_fpn_level(preset, first_stride):
    cfg = network_config(preset, first_stride=first_stride)
    W, H = cfg.image_size
    backbone = ResNet(18, 8, first_stride=first_stride)  # the strides, not the widths, set the shapes
    with torch.no_grad():
        feats = FPN(backbone.out_channels, 8, cfg.num_levels)(backbone(torch.zeros(1, 3, H, W)))
    assert len(feats) == cfg.num_levels
    assert feature_cells((W, H), FIRST_LEVEL_STRIDE) == tuple(feats[cfg.stride8_level].shape[-2:])


def test_first_hits_on_a_generated_scene_are_voxels_the_camera_observes(tiny_bench):
    """The target's voxel is the surface the generator's ray caster saw: it must lie in the camera's
    mask_camera (the generator marks the first surface voxel along each pixel as observed). Not
    every one does: the generator tests the ray of the pixel nearest to the voxel's centre, not
    the ray of the cell centre (3 % of hits here)."""
    ds = SynthDataset(tiny_bench["out"], split="train")
    f = ds[0]
    H, W = f.images.shape[2:4]
    cells = feature_cells((W, H), FIRST_LEVEL_STRIDE)
    inv_hits, total = 0, 0
    for k in range(f.num_uavs):
        depth, cls = first_hit(f.semantics[k], f.grid, f.ego_to_pixel[k, 0], cells, FIRST_LEVEL_STRIDE, 120.0)
        u, v = cell_centres(cells, FIRST_LEVEL_STRIDE)
        z = depth.reshape(-1)
        rows = np.isfinite(z)
        assert rows.mean() > 0.15  # the near part of the grid is in view (the upper image sees beyond it)
        inv = np.linalg.inv(f.ego_to_pixel[k, 0])
        pts = (inv @ np.stack([u * z, v * z, z, np.ones_like(z)])[:, rows])[:3].T  # ego [R, 3]
        idx = np.floor((pts - f.grid.lower) / np.asarray(f.grid.voxel_size)).astype(int)
        assert (f.semantics[k][tuple(idx.T)] == cls.reshape(-1)[rows]).all()
        assert (cls.reshape(-1)[rows] != FREE).all()
        inv_hits += int((~f.mask_camera[k][tuple(idx.T)]).sum())
        total += int(rows.sum())
    assert inv_hits / total < 0.05, (inv_hits, total)


def test_a_training_batch_carries_the_targets_and_the_losses_reach_both_heads(tiny_bench):
    from mcop_edge.models.data.source import ModelInput
    from mcop_edge.models.network.losses import LossConfig
    from mcop_edge.models.train import SwarmTorchDataset, train_step

    model = MCOP(network_config("tiny", depth_bins=8, image_classes=True))
    data = SwarmTorchDataset(tiny_bench["out"], "train", None, 0, ModelInput.of(model.cfg), model.cfg.depth_max)
    batch = {k: v[None] for k, v in data[0].items()}
    assert batch["depth"].shape == batch["image_class"].shape == (1, 4, 1, 16, 32)
    hit = torch.isfinite(batch["depth"])
    assert (batch["image_class"][hit] != FREE).all() and (batch["image_class"][~hit] == FREE).all()
    losses = train_step(model, batch, True, LossConfig())
    losses["loss"].backward()
    assert float(losses["depth"]) > 0 and float(losses["image_class"]) > 0
    assert model.depth.net[0].weight.grad.abs().sum() > 0
    assert model.image_classes.net[0].weight.grad.abs().sum() > 0
    for key, message in (("depth", "depth targets"), ("image_class", "image class targets")):
        partial = {k: v for k, v in batch.items() if k != key}
        with pytest.raises(ValueError, match=message):
            train_step(model, partial, True, LossConfig())


def _depth_model(cameras: int = 1, image_classes: bool = False, depth_space: str = "camera") -> MCOP:
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", depth_bins=16, num_cameras=cameras, image_classes=image_classes,
                                depth_space=depth_space)).eval()
    for m in model.modules():  # non-trivial offsets, attention and a depth distribution far from uniform
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, std=0.2)
    torch.nn.init.normal_(model.depth.net[3].weight, std=1.0)
    torch.nn.init.constant_(model.depth.raw_sharpness, 0.5)  # λ ≈ 0.97: a gate that changes the features
    return model


def _rig(cameras: int) -> torch.Tensor:
    K = G.intrinsics(256, 128, math.radians(80.0))
    mats = [G.ego_to_pixel(K, G.invert_rigid(G.rigid(G.camera_mount(2 * math.pi * i / cameras, math.radians(50.0)),
                                                     np.array([0.0, 0.0, 55.0])))) for i in range(cameras)]
    return torch.tensor(np.array(mats), dtype=torch.float32)[None]


def _runtime_form_error(model: MCOP, images: torch.Tensor, e2p: torch.Tensor) -> float:
    """Relative error of the runtime form's voxel features against the reference's."""
    with torch.no_grad():
        a, b = model.encode(images, e2p)["occ_feat"], runtime_form(model).encode(images, e2p)["occ_feat"]
    return float((a - b).abs().max() / a.abs().max())


def _exported_encoder_error(model: MCOP, path) -> float:
    """Relative error of the exported encoder under onnxruntime against the reference, one camera."""
    import onnxruntime as ort

    from mcop_edge.export.graphs import graph_io
    from mcop_edge.export.to_onnx import _export_graph

    _export_graph(runtime_form(model), "encoder", graph_io(model)["encoder"], path, 17)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    images = np.random.default_rng(0).integers(0, 256, (1, 128, 256, 3), dtype=np.uint8)
    rig = _rig(1)[0].numpy()
    occ, _ = session.run(None, {"images": images, "ego_to_pixel": rig})
    with torch.no_grad():
        ref = model.encode(torch.from_numpy(images)[None], torch.from_numpy(rig)[None])["occ_feat"][0].numpy()
    return float(np.abs(occ - ref).max() / np.abs(ref).max())


@pytest.mark.parametrize("cameras", [1, 2])
def test_runtime_form_of_a_depth_model_equals_the_reference(cameras):
    model = _depth_model(cameras)
    images = torch.randint(0, 256, (1, cameras, 128, 256, 3), dtype=torch.uint8)
    e2p = _rig(cameras)
    assert _runtime_form_error(model, images, e2p) < 1e-5
    with torch.no_grad():
        plain = MCOP(network_config("tiny", num_cameras=cameras)).eval()
        plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("depth.")})
        a, c = model.encode(images, e2p), plain.encode(images, e2p)
    assert float((a["occ_feat"] - c["occ_feat"]).abs().max()) > 1e-2  # the depth weighting changes the features


def test_exported_encoder_of_a_depth_model_runs_in_onnxruntime_without_the_image_class_head(tmp_path):
    import onnx

    model = _depth_model(image_classes=True)
    assert _exported_encoder_error(model, tmp_path / "encoder.onnx") < 1e-4
    names = [i.name for i in onnx.load(str(tmp_path / "encoder.onnx")).graph.initializer]
    assert any("depth" in n for n in names) and not any("image_classes" in n for n in names)  # training only


def test_a_depth_head_without_attention_is_a_training_target_only(tmp_path):
    """--depth-attention off: the head learns (its logits come out of encode) but the features do not read it,
    it has no sharpness parameter to stall DistributedDataParallel, and the exported encoder leaves it out."""
    import onnx

    from mcop_edge.export.graphs import graph_io
    from mcop_edge.export.to_onnx import _export_graph

    torch.manual_seed(0)
    model = MCOP(network_config("tiny", depth_bins=16, depth_attention=False)).eval()
    assert not hasattr(model.depth, "raw_sharpness")
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    with torch.no_grad():
        a = model.encode(images, _rig(1))
        torch.nn.init.normal_(model.depth.net[3].weight, std=5.0)  # a very different depth head
        b = model.encode(images, _rig(1))
    assert a["depth_logits"].shape == (1, 1, 17, 16, 32)
    assert float((a["depth_logits"] - b["depth_logits"]).abs().max()) > 1.0
    assert torch.equal(a["occ_feat"], b["occ_feat"])
    _export_graph(runtime_form(model), "encoder", graph_io(model)["encoder"], tmp_path / "encoder.onnx", 17)
    names = [i.name for i in onnx.load(str(tmp_path / "encoder.onnx")).graph.initializer]
    assert not any("depth" in n for n in names)


def test_ray_depth_mix_by_hand_and_starts_as_the_identity():
    from mcop_edge.models.network.depth import RayDepthMix

    mix = RayDepthMix(2, 1)
    x = torch.tensor([[1.0, -2.0], [0.5, 0.5]])  # [Q, C]
    d = torch.tensor([[50.0], [200.0]])  # [Q, A] m
    assert torch.equal(mix(x, d), x)  # W2 = 0 at the start: the attention without it
    with torch.no_grad():
        mix.mix.weight.copy_(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, -1.0]]))  # [d/100, x0 − d/100]
        mix.mix.bias.zero_()
        mix.out.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, 2.0]]))
        mix.out.bias.copy_(torch.tensor([0.0, 1.0]))
    # row 0: hidden = relu([0.5, 1 − 0.5]) = [0.5, 0.5] → x + [0.5, 2·0.5 + 1] = [1.5, 0]
    # row 1: hidden = relu([2, 0.5 − 2]) = [2, 0] → x + [2, 1] = [2.5, 1.5]
    assert mix(x, d).flatten().tolist() == pytest.approx([1.5, 0.0, 2.5, 1.5])


def _ray_model(cameras: int = 1) -> MCOP:
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", num_cameras=cameras, ray_depth=True)).eval()
    for layer in model.safe.layers:  # a trained-looking mix, not the identity it starts as
        torch.nn.init.normal_(layer.image_attn.ray.out.weight, std=0.5)
    return model


def test_ray_depth_changes_what_queries_along_one_ray_read():
    """Voxels in front of and behind a surface read the same pixels; with the mix, their features differ by depth."""
    model = _ray_model()
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    e2p = _rig(1)
    far = e2p.clone()
    far[..., :3, :] *= 1.5  # (u·d, v·d, d) all 1.5 times: every anchor on the same pixel, 1.5 times as deep
    with torch.no_grad():
        a, b = model.encode(images, e2p)["occ_feat"], model.encode(images, far)["occ_feat"]
        model.safe.layers[0].image_attn.ray = None
        model.safe.layers[1].image_attn.ray = None
        c, d = model.encode(images, e2p)["occ_feat"], model.encode(images, far)["occ_feat"]
    assert torch.allclose(c, d, atol=1e-5)  # without the mix, depth along the ray changes nothing
    assert float((a - b).abs().max()) > 1e-2


@pytest.mark.parametrize("cameras", [1, 2])
def test_runtime_form_of_a_ray_depth_model_equals_the_reference(cameras):
    images = torch.randint(0, 256, (1, cameras, 128, 256, 3), dtype=torch.uint8)
    assert _runtime_form_error(_ray_model(cameras), images, _rig(cameras)) < 1e-5


def test_exported_encoder_of_a_ray_depth_model_runs_in_onnxruntime(tmp_path):
    assert _exported_encoder_error(_ray_model(), tmp_path / "encoder.onnx") < 1e-4


def test_first_hit_height_by_hand():
    """Straight down from 21 m, 20 m of camera z reach the ground's top at 1 m; a level camera 2 m up sees a
    point d m away on its bottom row (2 pixels below the centre) at 2 − 2·d / f; no hit stays inf."""
    K = G.intrinsics(8, 8, math.radians(30.0))

    def height(pitch_deg, xyz, depth):
        cam = G.rigid(G.camera_mount(0.0, math.radians(pitch_deg)), np.array(xyz, float))
        e2p = torch.tensor(G.ego_to_pixel(K, G.invert_rigid(cam)), dtype=torch.float32)[None]
        return first_hit_height(torch.tensor(depth, dtype=torch.float32)[None], e2p, 4)[0]

    assert height(90, [3, -2, 21], [[20.0, 20.0], [20.0, 20.0]]).flatten().tolist() == pytest.approx([1.0] * 4,
                                                                                                     abs=1e-4)
    f = 4.0 / math.tan(math.radians(15.0))
    got = height(0, [0, 0, 2], [[5.0, math.inf], [10.0, 7.0]])
    assert got[0, 0] == pytest.approx(2.0 + 2.0 * 5.0 / f, abs=1e-4)  # the top row, 2 pixels above the centre
    assert math.isinf(got[0, 1])
    assert got[1].tolist() == pytest.approx([2.0 - 2.0 * 10.0 / f, 2.0 - 2.0 * 7.0 / f], abs=1e-4)


def test_height_targets_of_a_generated_scene_are_the_levels_of_the_first_hit_voxels(tiny_bench):
    """With depth_space "height" the depth head learns the level of the surface each cell sees: the z index of
    its first-hit voxel (found here by solving the projection, not by the inverse `first_hit_height` takes),
    0 on ground and road, "nothing" where the ray leaves the grid; the loss of `train_step` is taken on them."""
    from mcop_edge.models.data.source import ModelInput
    from mcop_edge.models.network.losses import LossConfig
    from mcop_edge.models.train import SwarmTorchDataset, train_step

    model = MCOP(network_config("tiny", depth_bins=16, depth_space="height"))
    assert model.cfg.depth_range == pytest.approx(25.6)
    data = SwarmTorchDataset(tiny_bench["out"], "train", None, 0, ModelInput.of(model.cfg), model.cfg.depth_max)
    item = data[0]
    e2p, depth, cls = item["ego_to_pixel"], item["depth"], item["image_class"]  # [K, N, ...]
    level = depth_bin_target(model.depth_target(depth.flatten(0, 1), e2p.flatten(0, 1)), 16, 25.6).view_as(depth)
    grid = model.cfg.output_grid  # the labels' grid: the loader fits the frames to the model
    u, v = cell_centres(tuple(depth.shape[-2:]), FIRST_LEVEL_STRIDE)
    for k in range(depth.shape[0]):
        z = depth[k, 0].numpy().reshape(-1).astype(np.float64)
        rows = np.isfinite(z)
        rhs = np.stack([u * z, v * z, z, np.ones_like(z)])[:, rows]
        pts = np.linalg.solve(e2p[k, 0].double().numpy(), rhs)[:3].T  # ego [R, 3]
        idx = np.floor((pts - grid.lower) / np.asarray(grid.voxel_size)).astype(int)
        assert (level[k, 0].reshape(-1)[rows].numpy() == idx[:, 2]).mean() > 0.995  # a hit on a level's face
        assert (level[k, 0].reshape(-1)[~rows] == 16).all()
    ground = (cls == GROUND) | (cls == 5)  # ground and road lie in the lowest level
    assert ground.any() and (level[ground] == 0).all() and (level[cls == BUILDING] > 0).float().mean() > 0.9
    batch = {k: v[None] for k, v in item.items()}
    losses = train_step(model, batch, True, LossConfig())
    with torch.no_grad():
        logits = model(batch["images"], batch["ego_to_pixel"], batch["world_from_ego"], batch["altitude"],
                       True)["depth_logits"]
    heights = model.depth_target(depth.flatten(0, 1), e2p.flatten(0, 1))  # [K·N, h, w] m
    assert float(losses["depth"]) == pytest.approx(float(depth_loss(logits.flatten(0, 2), heights, 25.6)), rel=1e-5)


def test_the_height_gate_of_an_anchor_does_not_depend_on_the_camera():
    """With gate_heights, SAFE's gate compares each anchor's own ego z with the bins: under the same depth
    logits two cameras at other heights and pitches weigh an anchor alike, as the ground is at height 0 in
    every image. In camera z they do not."""
    model = _depth_model(depth_space="height")
    logits = torch.randn(1, 17, 16, 32) * 3.0
    uv = torch.rand(1, 1, *model.safe.anchors.shape[:2], 2)  # the same pixels in both cameras
    _, _, d_low = project_anchors(model.safe.anchors, _rig(1), (256, 128))  # the anchors' camera z
    cam = G.rigid(G.camera_mount(0.3, math.radians(35.0)), np.array([5.0, -3.0, 80.0]))
    other = torch.tensor(G.ego_to_pixel(G.intrinsics(256, 128, math.radians(80.0)), G.invert_rigid(cam)),
                         dtype=torch.float32)[None, None]
    _, _, d_high = project_anchors(model.safe.anchors, other, (256, 128))
    weights = [model.safe.anchor_weights(uv, d, logits, 25.6, 1.0, heights) for heights in (True, False)
               for d in (d_low, d_high)]
    assert torch.equal(weights[0], weights[1])
    assert float((weights[2] - weights[3]).abs().max()) > 0.1
    z = model.safe.anchors[..., 2].expand_as(d_low)  # the ego z of each anchor: the gate of height bins
    assert torch.equal(weights[0], anchor_depth_weight(logits, uv, z, 25.6, 1.0))


def test_a_height_gate_model_runs_as_its_runtime_form_and_in_onnxruntime(tmp_path):
    model = _depth_model(depth_space="height")
    images = torch.randint(0, 256, (1, 1, 128, 256, 3), dtype=torch.uint8)
    assert _runtime_form_error(model, images, _rig(1)) < 1e-5
    assert _exported_encoder_error(model, tmp_path / "encoder.onnx") < 1e-4
    camera = _depth_model()
    with torch.no_grad():
        a, b = model.encode(images, _rig(1))["occ_feat"], camera.encode(images, _rig(1))["occ_feat"]
    assert float((a - b).abs().max()) > 1e-2  # the same weights: the bins' meaning changes the features


def test_height_bins_need_a_depth_head_and_do_not_take_the_ground_plane():
    with pytest.raises(ValueError, match="needs depth_bins > 0"):
        network_config("tiny", depth_space="height")
    with pytest.raises(ValueError, match="is not in its bins"):
        network_config("tiny", depth_bins=16, depth_space="height", depth_prior=True)
    with pytest.raises(ValueError, match="unknown depth_space"):
        network_config("tiny", depth_bins=16, depth_space="disparity")
