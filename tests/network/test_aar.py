"""AAR: the altitude map by hand, the masked reduction, and the ablation modes."""

import pytest
import torch

from mcop_edge.models.network.aar import AAR, altitude_map


def test_altitude_map_hand_computed():
    valid = torch.zeros(1, 4, 1, 3)
    valid[0, [0, 1], 0, 0] = 1  # indices 1 and 2 -> mean 1.5 -> 1.5 / 4
    valid[0, 3, 0, 1] = 1  # index 4 -> 1.0
    got = altitude_map(valid)[0, 0]
    assert torch.allclose(got, torch.tensor([1.5 / 4, 1.0, 0.0]))


def test_aar_masks_voxels_the_occupancy_head_calls_empty():
    aar = AAR(embed_dims=3, z_cells=2, bev_channels=3, mode="aar", threshold=0.5)
    with torch.no_grad():  # occupancy logit = +10 for z=0, -10 for z=1 by using channel 0 as a marker
        aar.occupancy.weight.zero_()
        aar.occupancy.weight[0, 0] = 20.0
        aar.occupancy.bias.fill_(-10.0)
        aar.psi.weight.zero_()
        for c in range(3):
            aar.psi.weight[c, c, 1, 1] = 1.0  # Ψ passes the reduced features through
        aar.psi.bias.zero_()
    occ = torch.zeros(1, 3, 2, 1, 1)
    occ[0, :, 0] = torch.tensor([1.0, 2.0, 3.0])[:, None, None]  # z=0: marker 1 -> valid
    occ[0, :, 1] = torch.tensor([0.0, 7.0, 7.0])[:, None, None]  # z=1: marker 0 -> invalid
    bev, logits = aar(occ)
    assert logits.shape == (1, 2, 1, 1) and bev.shape == (1, 3, 1, 1)
    assert torch.allclose(bev[0, :, 0, 0], torch.tensor([0.5, 1.0, 1.5]))  # (1/Z)·Σ M_z F, z=1 left out


@pytest.mark.parametrize("mode,channels", [("aar", 5), ("avg", 5), ("conv", 5), ("none", 16 * 4)])
def test_modes_shapes(mode, channels):
    aar = AAR(embed_dims=16, z_cells=4, bev_channels=5, mode=mode)
    bev, logits = aar(torch.randn(2, 16, 4, 6, 7))
    assert bev.shape == (2, channels, 6, 7) and aar.out_channels == channels
    assert logits.shape == (2, 4, 6, 7)


@pytest.mark.parametrize("kwargs,message", [({"mode": "zip"}, "unknown compress mode 'zip'"),
                                            ({"threshold": 1.5}, "threshold must be in")])
def test_bad_configs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AAR(embed_dims=8, z_cells=2, **kwargs)


def test_straight_through_keeps_the_forward_and_lets_the_task_loss_reach_the_occupancy_logits():
    torch.manual_seed(0)
    occ = torch.randn(1, 4, 3, 5, 5)
    plain = AAR(4, 3, 2, "aar")
    st = AAR(4, 3, 2, "aar", straight_through=True)
    st.load_state_dict(plain.state_dict())
    for m in (plain, st):
        m.train()
        m.zero_grad()
        bev, _ = m(occ)
        bev.square().sum().backward()  # a loss on the transmitted features only
    assert torch.equal(plain(occ)[0], st(occ)[0])
    assert plain.occupancy.weight.grad is None  # the hard threshold blocks it
    assert st.occupancy.weight.grad.abs().sum() > 0
    st.eval()
    assert torch.equal(st(occ)[0], plain.eval()(occ)[0])
