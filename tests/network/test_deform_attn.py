"""The deformable sampling core against a plain bilinear reference, and the module around it."""

import pytest
import torch

from mcop_edge.models.network.deform_attn import MSDeformAttn, ms_deform_attn


def bilinear_reference(value, shapes, locations, weights):
    """Per-sample bilinear interpolation written out (pixel centres at (i + 0.5) / size, zeros
    outside), in plain indexing: no grid_sample."""
    B, _, heads, c = value.shape
    _, Q, _, L, P, _ = locations.shape
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    out = torch.zeros(B, Q, heads, c, dtype=value.dtype)
    for b in range(B):
        for q in range(Q):
            for m in range(heads):
                for lvl, (h, w) in enumerate(shapes):
                    level = value[b, starts[lvl]:starts[lvl + 1], m].view(h, w, c)
                    for p in range(P):
                        x = locations[b, q, m, lvl, p, 0] * w - 0.5
                        y = locations[b, q, m, lvl, p, 1] * h - 0.5
                        x0, y0 = int(torch.floor(x)), int(torch.floor(y))
                        sample = torch.zeros(c, dtype=value.dtype)
                        for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
                            for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
                                if 0 <= yy < h and 0 <= xx < w:
                                    sample += wy * wx * level[yy, xx]
                        out[b, q, m] += weights[b, q, m, lvl, p] * sample
    return out.flatten(2)


def test_sampling_core_equals_the_bilinear_reference_in_float64():
    torch.manual_seed(0)
    shapes = [(6, 9), (3, 5), (2, 2)]
    B, Q, heads, c, P = 2, 5, 2, 3, 3
    value = torch.randn(B, sum(h * w for h, w in shapes), heads, c, dtype=torch.float64)
    locations = torch.rand(B, Q, heads, len(shapes), P, 2, dtype=torch.float64) * 1.2 - 0.1  # some outside
    weights = torch.rand(B, Q, heads, len(shapes), P, dtype=torch.float64)
    got = ms_deform_attn(value, shapes, locations, weights)
    assert got.shape == (B, Q, heads * c)
    assert torch.allclose(got, bilinear_reference(value, shapes, locations, weights), atol=1e-12)
    # a tensor of spatial shapes works the same
    assert torch.equal(got, ms_deform_attn(value, torch.tensor(shapes), locations, weights))


def test_module_output_and_gradients_reach_offsets_weights_and_value():
    torch.manual_seed(0)
    shapes = [(8, 16), (4, 8)]
    attn = MSDeformAttn(embed_dims=32, num_heads=4, num_levels=2, num_points=3)
    query = torch.randn(2, 7, 32, requires_grad=True)
    value = torch.randn(2, sum(h * w for h, w in shapes), 32, requires_grad=True)
    out = attn(query, torch.rand(2, 7, 2, 2), value, shapes)
    assert out.shape == (2, 7, 32)
    out.square().sum().backward()
    # offsets and weights start as zero maps of the query (Deformable DETR's init), so the query's own
    # gradient is zero at first; the layers that read it learn from the first step
    assert value.grad.abs().sum() > 0
    assert attn.sampling_offsets.weight.grad.abs().sum() > 0 and attn.attention_weights.weight.grad.abs().sum() > 0


def test_masked_values_do_not_contribute():
    torch.manual_seed(1)
    shapes = [(4, 4)]
    attn = MSDeformAttn(embed_dims=8, num_heads=2, num_levels=1, num_points=2)
    query, ref = torch.randn(1, 3, 8), torch.rand(1, 3, 1, 2)
    value = torch.randn(1, 16, 8)
    mask = torch.ones(1, 16, dtype=torch.bool)
    out = attn(query, ref, value, shapes, value_mask=mask)
    assert torch.allclose(out, attn.output_proj.bias.expand_as(out))


@pytest.mark.parametrize("kwargs,message", [
    ({"embed_dims": 30, "num_heads": 4}, "embed_dims must be divisible by num_heads, got embed_dims=30"),
    ({"num_points": 0}, "num_points must be at least 1, got 0"),
])
def test_bad_configs_raise_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MSDeformAttn(**kwargs)


def test_wrong_level_count_is_reported():
    attn = MSDeformAttn(embed_dims=8, num_heads=2, num_levels=2)
    with pytest.raises(ValueError, match="expected 2 levels"):
        attn(torch.randn(1, 1, 8), torch.rand(1, 1, 1, 2), torch.randn(1, 16, 8), [(4, 4)])
