"""DMPG's quality score and masks against values computed by hand."""

import math

import torch

from mcop_edge.models.network.dmpg import DMPG, DMPGConfig
from mcop_edge.runtime.bev_warp import BevGeometry

# one row of four 10 m cells: centres at x = −15, −5, 5, 15 m, y = 0, so d = 15, 5, 5, 15 m
GEOM = BevGeometry(shape=(1, 4), cell=(10.0, 10.0))


def dmpg_with_constant_g(g: float, cfg: DMPGConfig | None = None) -> DMPG:
    """A DMPG whose perception map is sigmoid⁻¹(g) everywhere."""
    m = DMPG(2, GEOM, cfg or DMPGConfig())
    with torch.no_grad():
        for conv in (m.conv1, m.conv2):
            conv.weight.zero_()
            conv.bias.zero_()
        m.conv2.bias.fill_(math.log(g / (1 - g)))
    return m


def test_quality_is_alpha_cos_plus_beta_g_over_epsilon():
    out = dmpg_with_constant_g(0.7)(torch.randn(1, 2, 1, 4), torch.tensor([20.0]))
    cos_far, cos_near = 20 / math.hypot(20, 15), 20 / math.hypot(20, 5)  # h / √(h² + d²): 0.8 and 0.970
    want = [0.5 * c + 0.5 * 0.7 for c in (cos_far, cos_near, cos_near, cos_far)]  # 0.75, 0.835, 0.835, 0.75
    assert torch.allclose(out["quality"][0, 0], torch.tensor(want), atol=1e-6)
    assert out["support"][0, 0].tolist() == [False, True, True, False]  # quality > ξ = 0.8
    assert torch.equal(out["request"], ~out["support"])


def test_weights_epsilon_and_a_tie_at_the_threshold():
    cfg = DMPGConfig(alpha=0.2, beta=0.6, epsilon=2.0, threshold=0.5)
    out = dmpg_with_constant_g(0.5, cfg)(torch.zeros(1, 2, 1, 4), torch.tensor([15.0]))
    cos = [15 / math.hypot(15, d) for d in (15, 5, 5, 15)]
    want = torch.tensor([0.2 * c + 0.6 * 0.5 / 2.0 for c in cos])
    assert torch.allclose(out["quality"][0, 0], want, atol=1e-6)
    tie = dmpg_with_constant_g(0.5, DMPGConfig(alpha=0.0, beta=1.0, threshold=0.5))
    assert not tie(torch.zeros(1, 2, 1, 4), torch.tensor([15.0]))["support"].any()  # strictly greater than ξ


def test_higher_altitude_raises_far_cells_more():
    m = dmpg_with_constant_g(0.5)
    low, high = (m(torch.zeros(1, 2, 1, 4), torch.tensor([h]))["quality"][0, 0] for h in (10.0, 100.0))
    assert (high > low).all() and (high - low)[0] > (high - low)[1]
