"""The warp τ: known motions by hand, and the torch version equal to the numpy runtime version."""

import numpy as np
import pytest
import torch

from mcop_edge.models.network import bev_warp as TW
from mcop_edge.runtime import bev_warp as RW
from mcop_edge.runtime import geometry as G

GEOM = RW.BevGeometry(shape=(16, 16), cell=(2.0, 2.0))


def affine(dst_pos, dst_yaw, src_pos, src_yaw):
    return RW.src_from_dst(G.world_from_ego(np.array(dst_pos), dst_yaw), G.world_from_ego(np.array(src_pos), src_yaw))


def test_same_pose_is_the_identity():
    src = np.random.default_rng(0).random((3, 16, 16))
    A = affine([5, 5, 50], 0.3, [5, 5, 60], 0.3)  # altitude does not matter
    assert np.allclose(RW.warp_features(src, GEOM, A), src)
    assert np.array_equal(RW.warp_mask(src[0] > 0.5, GEOM, A), src[0] > 0.5)


def test_a_peer_one_cell_ahead_shifts_its_map_by_one_column():
    src = np.random.default_rng(1).random((2, 16, 16))
    A = affine([0, 0, 0], 0.0, [2.0, 0, 0], 0.0)  # the sender is 2 m (one cell) further along x
    out = RW.warp_features(src, GEOM, A)
    assert np.allclose(out[:, :, 1:], src[:, :, :-1])  # receiver column ix = sender column ix-1
    assert np.allclose(out[:, :, 0], 0.0)  # outside the sender's grid


def test_a_peer_turned_left_by_90_degrees():
    src = np.zeros((1, 16, 16))
    src[0, 8, 12] = 1.0  # sender: a cell ahead of it (x > 0), on its axis (y ≈ 0)
    A = affine([0, 0, 0], 0.0, [0, 0, 0], np.pi / 2)  # the sender faces the receiver's +y (left)
    out = RW.warp_features(src, GEOM, A)
    iy, ix = np.unravel_index(np.argmax(out[0]), out[0].shape)
    x, y = GEOM.centres()[iy, ix]
    assert y > 0 and abs(x) < 2.0  # ahead of the sender = left of the receiver


@pytest.mark.parametrize("seed", range(4))
def test_torch_warp_equals_the_runtime_warp(seed):
    rng = np.random.default_rng(seed)
    src = rng.standard_normal((4, 16, 16))
    mask = rng.random((16, 16)) > 0.5
    A = affine([*rng.uniform(-10, 10, 2), 50], rng.uniform(-3, 3), [*rng.uniform(-10, 10, 2), 55], rng.uniform(-3, 3))
    At = torch.tensor(A)[None]
    ref = RW.warp_features(src, GEOM, A)
    got = TW.warp_features(torch.tensor(src)[None], GEOM, At)[0].numpy()
    assert np.allclose(got, ref, atol=1e-9)
    ref_m = RW.warp_mask(mask, GEOM, A)
    got_m = TW.warp_mask(torch.tensor(mask)[None], GEOM, At)[0].numpy() > 0.5
    assert np.array_equal(got_m, ref_m)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_masks_round_half_cells_the_same_way_in_both_paths(dtype):
    """A peer exactly half a cell away puts every sample on a tie: both paths take floor(x + 0.5)
    (grid_sample's nearest mode, half to even, would differ on every other column)."""
    mask = np.random.default_rng(7).random((16, 16)) > 0.5
    A = affine([0, 0, 0], 0.0, [1.0, -1.0, 0], 0.0)  # 1 m = half a 2 m cell along x and y
    ref = RW.warp_mask(mask, GEOM, A)
    got = TW.warp_mask(torch.tensor(mask)[None], GEOM, torch.tensor(A, dtype=dtype)[None])[0].numpy() > 0.5
    assert np.array_equal(got, ref)
    assert np.array_equal(ref[:-1, :], mask[1:, :])  # the tie goes up: receiver row iy reads sender row iy + 1


def test_torch_warp_is_differentiable():
    src = torch.randn(1, 2, 16, 16, requires_grad=True)
    A = torch.tensor(affine([0, 0, 0], 0.1, [3, -2, 0], -0.4))[None]
    TW.warp_features(src, GEOM, A).sum().backward()
    assert src.grad.abs().sum() > 0


@pytest.mark.parametrize("mode", ["dmpg", "full"])
def test_runtime_selection_and_aggregation_equal_the_training_code(mode):
    from mcop_edge.models.network.cafi import aggregate
    from mcop_edge.models.network.dmpg import DMPG, DMPGConfig
    from mcop_edge.runtime import collab

    rng = np.random.default_rng(5)
    dmpg = DMPG(4, GEOM, DMPGConfig(mode=mode))
    ego_request = rng.random((16, 16)) < 0.6
    feats_np, cells_np, feats_t, cells_t = [], [], [], []
    for pos, yaw in (([6.0, -3.0, 0], 0.4), ([-9.0, 5.0, 0], -1.2)):
        bev = rng.standard_normal((4, 16, 16)).astype(np.float32)
        support = rng.random((16, 16)) < 0.5
        A = affine([0, 0, 0], 0.1, pos, yaw)
        f, c = collab.select(bev, support, ego_request, GEOM, A, mode)
        ft, ct = dmpg.select(torch.from_numpy(bev)[None], torch.from_numpy(support)[None],
                             torch.from_numpy(ego_request)[None], torch.from_numpy(A).float()[None])
        assert np.array_equal(c, ct[0].numpy()) and c.any() and not c.all()
        assert np.allclose(f, ft[0].numpy(), atol=1e-5)
        feats_np.append(f), cells_np.append(c), feats_t.append(ft), cells_t.append(ct)
    received, mask = collab.aggregate(feats_np, cells_np, (4, 16, 16))
    received_t, mask_t = aggregate(feats_t, cells_t, feats_t[0])
    assert np.array_equal(mask, mask_t[0].numpy()) and np.allclose(received, received_t[0].numpy(), atol=1e-5)
    empty, none = collab.aggregate([], [], (4, 16, 16))
    assert not empty.any() and not none.any() and empty.shape == (4, 16, 16)


def test_the_warp_stays_float32_under_bfloat16_autocast():
    """`mcop-edge train --amp on`: the sampling positions must not be rounded to bfloat16 (a cell's
    position in metres times a rotation); only the sampled features are."""
    rng = np.random.default_rng(5)
    src = torch.tensor(rng.standard_normal((1, 4, 16, 16)), dtype=torch.float32)
    mask = torch.tensor(rng.random((1, 16, 16)) > 0.5).float()
    At = torch.tensor(affine([3.3, -7.1, 50], 0.7, [-4.2, 6.6, 55], -1.1), dtype=torch.float32)[None]
    ref_f, ref_m = TW.warp_features(src, GEOM, At), TW.warp_mask(mask, GEOM, At)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pix = TW.source_pixels(GEOM, At)
        got_f = TW.warp_features(src.bfloat16(), GEOM, At)
        got_m = TW.warp_mask(mask, GEOM, At)
    assert pix.dtype == torch.float32 and torch.equal(pix, TW.source_pixels(GEOM, At))
    assert torch.equal(got_m, ref_m)
    assert torch.allclose(got_f, ref_f, atol=0.02 * float(ref_f.abs().max()))  # only the inputs' bfloat16 rounding
