"""SAFE: anchor projection, the camera gate of Voxel-Image Attention, shapes and gradients."""

import numpy as np
import pytest
import torch

from mcop_edge.models.network.config import PRESETS
from mcop_edge.models.network.safe import (
    SAFE,
    SAFEConfig,
    VoxelImageAttention,
    anchor_points,
    level_scale,
    project_anchors,
    seen_queries,
)
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid

GRID = EgoGrid((8, 8, 2), (12.5, 12.5, 12.8))


def oblique_ego_to_pixel(W=64, H=32, pitch=0.8, altitude=50.0) -> torch.Tensor:
    K = G.intrinsics(W, H, np.deg2rad(80))
    world_from_cam = G.rigid(G.camera_mount(0.0, pitch), np.array([0.0, 0.0, altitude]))
    cam_from_ego = G.invert_rigid(world_from_cam) @ G.world_from_ego(np.zeros(3), 0.0)
    return torch.tensor(G.ego_to_pixel(K, cam_from_ego), dtype=torch.float32)


def test_anchor_points_sit_inside_their_voxels_in_z_major_order():
    pts = anchor_points(GRID, 4)
    assert pts.shape == (8 * 8 * 2, 4, 3)
    q = 1 * 64 + 2 * 8 + 3  # z=1, y=2, x=3
    assert torch.allclose(pts[q, :, 0], torch.tensor(-50 + 3.5 * 12.5))
    assert torch.allclose(pts[q, :, 1], torch.tensor(-50 + 2.5 * 12.5))
    assert (pts[q, :, 2] > 12.8).all() and (pts[q, :, 2] < 25.6).all()


def test_projection_matches_runtime_geometry_and_flags_points_out_of_view():
    E = oblique_ego_to_pixel()
    pts = anchor_points(GRID, 2)
    uv, valid, z = project_anchors(pts, E[None, None], (64, 32))
    ref_uv, depth = G.project(E.double().numpy(), pts.double().numpy())
    assert np.allclose(z[0, 0].numpy(), depth, rtol=1e-5)
    inside = (depth > 1e-3) & (ref_uv[..., 0] >= -0.5) & (ref_uv[..., 0] <= 63.5) & \
        (ref_uv[..., 1] >= -0.5) & (ref_uv[..., 1] <= 31.5)
    assert np.array_equal(valid[0, 0].numpy(), inside)
    assert 0 < inside.mean() < 1  # a forward camera sees part of the grid
    got = uv[0, 0].numpy() * [64, 32] - 0.5
    assert np.allclose(got[inside], ref_uv[inside], atol=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # `train --amp on`: u·d ~ 1e4 must stay float32
        uv_amp, valid_amp, z_amp = project_anchors(pts, E[None, None], (64, 32))
    assert uv_amp.dtype == torch.float32 and torch.equal(uv_amp, uv) and torch.equal(valid_amp, valid)


def test_a_camera_that_sees_nothing_contributes_nothing():
    cfg = SAFEConfig(query_grid=GRID, embed_dims=16, num_heads=2, num_levels=2)
    via = VoxelImageAttention(cfg)
    torch.nn.init.normal_(via.attention_weights.weight)  # not the zero init: weights depend on the query
    feats = [torch.randn(2, 16, 4, 8), torch.randn(2, 16, 2, 4)]  # B=1, N=2 cameras
    query = torch.randn(1, 128, 16)
    uv = torch.rand(1, 2, 128, 4, 2)
    valid = torch.zeros(1, 2, 128, 4, dtype=torch.bool)
    valid[:, 0] = True  # camera 0 sees every anchor, camera 1 none
    ONE = torch.ones(2, 2)
    both = via(query, uv, valid, feats, ONE)
    feats_noise = [f.clone() for f in feats]
    for f in feats_noise:
        f[1] = torch.randn_like(f[1]) * 100  # change what camera 1 sees
    assert torch.allclose(both, via(query, uv, valid, feats_noise, ONE), atol=1e-5)
    only0 = via(query, uv[:, :1], valid[:, :1], [f[:1] for f in feats], ONE)
    assert torch.allclose(both, only0, atol=1e-5)  # the average is over cameras that see the query
    none = via(query, uv, torch.zeros_like(valid), feats, ONE)
    assert torch.allclose(none, via.output_proj.bias.expand_as(none), atol=1e-6)


def test_seen_queries_puts_each_members_seen_queries_first_in_order():
    valid = torch.zeros(2, 2, 6, 3, dtype=torch.bool)  # B=2 members, N=2 cameras, Q=6, A=3
    valid[0, 0, 4, 1] = True
    valid[0, 1, 1, 2] = True  # member 0: queries 1 and 4, each by one camera
    valid[1, 1, [0, 2, 5], 0] = True  # member 1: queries 0, 2 and 5
    assert seen_queries(valid).tolist() == [[1, 4, 0], [0, 2, 5]]  # member 0's third: an unseen query as padding
    assert seen_queries(torch.zeros(1, 1, 6, 3, dtype=torch.bool)).shape == (1, 1)  # nothing seen: one padding


@pytest.mark.parametrize("ray_depth", [False, True])
def test_sampling_only_the_seen_queries_is_the_function_and_gradients_of_sampling_all(ray_depth):
    torch.manual_seed(0)
    cfg = SAFEConfig(query_grid=GRID, embed_dims=16, num_heads=2, num_levels=2, ray_depth=ray_depth)
    via = VoxelImageAttention(cfg)
    for p in via.parameters():  # not the zero inits: offsets, weights and the ray mix depend on the query
        torch.nn.init.normal_(p, std=0.3)
    B, N, Q = 2, 2, 128
    query = torch.randn(B, Q, 16, requires_grad=True)
    feats = [torch.randn(B * N, 16, 4, 8, requires_grad=True), torch.randn(B * N, 16, 2, 4, requires_grad=True)]
    uv = torch.rand(B, N, Q, 4, 2)
    valid = torch.rand(B, N, Q, 4) < torch.tensor([0.05, 0.3]).view(B, 1, 1, 1)  # members see different shares
    weight, depth = torch.rand(B, N, Q, 4), torch.rand(B, N, Q, 4) * 100
    counts = valid.any(-1).any(1).sum(1)
    assert 0 < counts.min() < counts.max() < Q and seen_queries(valid).shape == (B, counts.max())  # with padding

    def grads(out):
        via.zero_grad()
        for t in [query, *feats]:
            t.grad = None
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        return [t.grad.clone() for t in [query, *feats]] + [p.grad.clone() for p in via.parameters()]

    compact = via(query, uv, valid, feats, torch.ones(2, 2), weight, depth)
    g_compact = grads(compact)
    every = via.output_proj(via._sample(query, uv, valid, feats, torch.ones(2, 2), weight, depth))  # all Q sampled
    g_every = grads(every)
    assert torch.allclose(compact, every, atol=1e-5)
    unseen = ~valid.any(-1).any(1)  # [B, Q]
    assert torch.equal(compact[unseen], via.output_proj.bias.expand(int(unseen.sum()), -1))
    for a, b in zip(g_compact, g_every):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4)


def test_safe_shapes_and_gradients_reach_queries_and_features():
    torch.manual_seed(0)
    cfg = SAFEConfig(query_grid=GRID, embed_dims=16, num_heads=2, num_levels=2, layers=2, ffn_dims=32)
    safe = SAFE(cfg)
    feats = [torch.randn(2, 16, 4, 8, requires_grad=True), torch.randn(2, 16, 2, 4, requires_grad=True)]
    E = oblique_ego_to_pixel()[None, None].repeat(2, 1, 1, 1)  # B=2, N=1
    occ = safe(feats, E, (64, 32))
    assert occ.shape == (2, 16, 2, 8, 8)  # [B, C, Z', Y', X']
    occ.square().mean().backward()
    assert safe.queries.grad.abs().sum() > 0
    assert all(f.grad.abs().sum() > 0 for f in feats)


def coordinate_maps(level_shapes, stride=8):
    """Per level [1, 2, h, w]: each feature cell's centre in image pixels (x, y), centres at integers."""
    maps = []
    for i, (h, w) in enumerate(level_shapes):
        s = stride * 2**i
        ys, xs = torch.meshgrid((torch.arange(h) + 0.5) * s - 0.5, (torch.arange(w) + 0.5) * s - 0.5, indexing="ij")
        maps.append(torch.stack([xs, ys])[None].float())
    return maps


def registration_probe(levels: int, first_stride: int = 8) -> VoxelImageAttention:
    """Voxel-Image Attention that returns the mean over levels of the sampled (x, y) pixel maps:
    identity projections, no offsets, uniform weights."""
    via = VoxelImageAttention(SAFEConfig(query_grid=GRID, embed_dims=2, num_heads=1, num_levels=levels,
                                         first_stride=first_stride, anchors=1, image_points=1))
    with torch.no_grad():
        for lin in (via.value_proj, via.output_proj):
            lin.weight.copy_(torch.eye(2))
            lin.bias.zero_()
        via.sampling_offsets.bias.zero_()
    return via


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("first_stride", [8, 4])
def test_every_level_is_registered_with_the_image(preset, first_stride):
    """A pixel's position read back from every FPN level's own map of pixel centres is that pixel:
    holds when the image sides are not multiples of the strides (the paper's 1600 × 900), with the
    pyramid starting at stride 8 or 4."""
    from mcop_edge.export.runtime_forms import FastVoxelImageAttention

    cfg = PRESETS[preset]
    W, H = cfg.image_size
    L, s0 = cfg.num_levels, first_stride
    shapes = [(-(-H // (s0 * 2**i)), -(-W // (s0 * 2**i))) for i in range(L)]  # ceil, as the strided convs give
    # pixels between the first and last cell centres of every level, where bilinear sampling is exact
    pixels = torch.tensor([[W * 0.3, H * 0.2], [W * 0.5, H * 0.55], [W * 0.7, H * 0.85]])
    uv = ((pixels + 0.5) / torch.tensor([W, H], dtype=torch.float32)).view(1, 1, 3, 1, 2)
    valid = torch.ones(1, 1, 3, 1, dtype=torch.bool)
    query = torch.zeros(1, 3, 2)
    feats = coordinate_maps(shapes, s0)
    scale = level_scale((W, H), shapes, s0)
    via = registration_probe(L, s0)
    got = via(query, uv, valid, feats, scale)[0]
    assert torch.allclose(got, pixels, atol=1e-2), (got, pixels)
    fast = FastVoxelImageAttention(via, shapes, (W, H))
    assert torch.allclose(fast(query, uv, valid, feats, scale)[0], pixels, atol=1e-2)
    if preset == "paper" and s0 == 8:  # without the per-level scale the bottom row drifts by most of a stride-64 cell
        drift = (via(query, uv, valid, feats, torch.ones(L, 2))[0] - pixels).abs().max()
        assert drift > 5.0


def test_level_scale_is_one_where_the_strides_divide_the_image():
    assert torch.equal(level_scale((256, 128), [(16, 32), (8, 16), (4, 8)]), torch.ones(3, 2))
    k = level_scale((1600, 900), [(113, 200), (57, 100), (29, 50), (15, 25)])
    assert torch.allclose(k[:, 1], torch.tensor([900 / 904, 900 / 912, 900 / 928, 900 / 960]))
    assert torch.equal(k[:, 0], torch.ones(4))
