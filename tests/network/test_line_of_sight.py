"""Line of sight (models/network/line_of_sight.py): each output voxel samples the stride-8 map at its
own projection, with its camera depth, for the decoder."""

import math

import numpy as np
import pytest
import torch

from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.line_of_sight import LineOfSight
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid


def _camera(width: int = 64, height: int = 32, pitch_deg: float = 50.0,
            position: tuple[float, float, float] = (-40.0, 0.0, 40.0)) -> np.ndarray:
    """ego_to_pixel [4, 4] of a camera at `position` (ego frame, m) looking along +x, pitched down."""
    K = G.intrinsics(width, height, math.radians(80.0))
    mount = G.rigid(G.camera_mount(0.0, math.radians(pitch_deg)), np.array(position))
    return G.ego_to_pixel(K, G.invert_rigid(mount))


def _by_hand(los: LineOfSight) -> None:
    """Weights that make los(v) = [u_cell(v), d(v) / 100 m, 0]: the stride-8 map's channel 0 is the
    column of its cell, P passes it to hidden channel 0, w the depth to channel 1, W2 keeps both."""
    with torch.no_grad():
        for layer in (los.proj, los.out):
            layer.weight.zero_()
            layer.bias.zero_()
        los.proj.weight[0, 0] = 1.0
        los.depth.zero_()
        los.depth[1] = 1.0
        los.out.weight[0, 0] = 1.0
        los.out.weight[1, 1] = 1.0


def test_each_voxel_reads_its_own_pixel_and_depth():
    W, H, stride = 64, 32, 8
    grid = EgoGrid((6, 4, 3), (4.0, 4.0, 3.0))  # 24 m × 16 m × 9 m in front of the camera, below it
    los = LineOfSight(grid, channels=2, out_channels=3)
    _by_hand(los)
    w, h = W // stride, H // stride
    feat = torch.zeros(1, 2, h, w)
    feat[0, 0] = torch.arange(w, dtype=torch.float32)  # channel 0 = the cell's column
    e2p = _camera(W, H)
    out = los(feat, torch.tensor(e2p, dtype=torch.float32)[None, None], (W, H))[0]  # [3, Z, Y, X]
    seen = 0
    for (x, y, z), centre in zip(np.ndindex(*grid.shape), grid.centers().reshape(-1, 3)):
        ud, vd, d, _ = e2p @ np.append(centre, 1.0)
        u, v = ud / d, vd / d
        col, row = (u + 0.5) / stride - 0.5, (v + 0.5) / stride - 0.5  # on the map, cell centres at integers
        if not (0.0 <= col <= w - 1 and 0.0 <= row <= h - 1):  # bilinear reads zeros beyond the outer centres
            continue
        seen += 1
        assert out[0, z, y, x].item() == pytest.approx(col, abs=1e-4)
        assert out[1, z, y, x].item() == pytest.approx(d / 100.0, abs=1e-5)
        assert out[2, z, y, x].item() == 0.0
    assert seen > 20


def test_a_voxel_no_camera_sees_gets_zero_and_cameras_are_averaged():
    W, H = 64, 32
    grid = EgoGrid((2, 1, 1), (4.0, 4.0, 3.0))  # voxel centres at x = ±2 m
    los = LineOfSight(grid, channels=2, out_channels=3)
    _by_hand(los)
    feat = torch.ones(2, 2, H // 8, W // 8)
    past = torch.tensor(_camera(W, H, 30.0, (10.0, 0.0, 20.0)), dtype=torch.float32)  # looks away from them
    facing = torch.tensor(_camera(W, H, 30.0, (-30.0, 0.0, 20.0)), dtype=torch.float32)
    alone = los(feat[:1], past[None, None], (W, H))
    assert torch.equal(alone, torch.zeros_like(alone))  # nobody sees them: zeros
    only_facing = los(feat[1:], facing[None, None], (W, H))
    assert float(only_facing[:, :2].detach().abs().min()) > 0  # both voxels seen (channel 2 is 0 by hand)
    both = los(feat, torch.stack([past, facing])[None], (W, H))
    torch.testing.assert_close(both, only_facing)  # the mean over the cameras that see a voxel, not over all


def test_a_model_with_it_starts_as_the_model_without_it():
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", line_of_sight=True)).eval()
    plain = MCOP(network_config("tiny")).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("los.")})
    images = torch.randint(0, 256, (1, 2, 1, 128, 256, 3), dtype=torch.uint8,
                           generator=torch.Generator().manual_seed(1))
    e2p = torch.tensor(np.stack([_camera(256, 128, 50.0, (0.0, 0.0, 55.0)), _camera(256, 128, 40.0, (0.0, 0.0, 50.0))]),
                       dtype=torch.float32)[None, :, None]
    world = torch.eye(4).repeat(1, 2, 1, 1)
    world[0, 1, 0, 3] = 12.0
    altitude = torch.tensor([[55.0, 50.0]])
    with torch.no_grad():
        a = model(images, e2p, world, altitude)["logits"]
        b = plain(images, e2p, world, altitude)["logits"]
    torch.testing.assert_close(a, b)  # W2 = 0 at the start
    enc = model.encode(images[0, :1], e2p[0, :1])
    assert enc["los_feat"].shape == (1, model.cafi.out_channels, 16, 64, 64)  # [B, C_dec, Z, Y, X]


def test_voxels_along_one_ray_differ_by_their_depth_and_fuse_needs_them():
    torch.manual_seed(0)
    model = MCOP(network_config("tiny", line_of_sight=True)).eval()
    torch.nn.init.normal_(model.los.out.weight, std=0.5)  # a trained-looking layer, not the zeros it starts as
    feat = torch.randn(1, 64, 16, 32)
    e2p = torch.tensor(_camera(256, 128, 50.0, (0.0, 0.0, 55.0)), dtype=torch.float32)[None, None]
    far = e2p.clone()
    far[..., :3, :] *= 1.5  # every voxel on the same pixel, 1.5 times as deep
    with torch.no_grad():
        near_out, far_out = model.los(feat, e2p, (256, 128)), model.los(feat, far, (256, 128))
        assert float((near_out - far_out).abs().max()) > 1e-2
        model.los.depth.zero_()  # blind to depth: the same pixels, the same features
        torch.testing.assert_close(model.los(feat, e2p, (256, 128)), model.los(feat, far, (256, 128)),
                                   atol=1e-4, rtol=0)  # the projection's rounding at 1.5 times the depth
    occ = torch.zeros(1, 64, 4, 32, 32)
    received, cells = torch.zeros(1, 8, 32, 32), torch.zeros(1, 32, 32, dtype=torch.bool)
    with pytest.raises(ValueError, match="los_feat"):
        model.fuse(occ, received, cells)
    with pytest.raises(ValueError, match="los_feat"):
        MCOP(network_config("tiny")).fuse(occ, received, cells, near_out)
