"""ResNet + FPN: strides, channels, local weights."""

import pytest
import torch

from mcop_edge.models.network.backbone import FPN, ResNet


@pytest.mark.parametrize("depth,width,channels", [(18, 16, [32, 64, 128]), (50, 8, [64, 128, 256])])
def test_resnet_strides_and_channels(depth, width, channels):
    net = ResNet(depth, width).eval()
    feats = net(torch.randn(1, 3, 128, 256))
    assert net.out_channels == channels
    assert [tuple(f.shape[1:]) for f in feats] == [(channels[0], 16, 32), (channels[1], 8, 16), (channels[2], 4, 8)]


def test_fpn_levels_with_an_extra_stride_64_level():
    net = ResNet(18, 16)
    fpn = FPN(net.out_channels, 32, levels=4)
    outs = fpn(net(torch.randn(2, 3, 128, 256)))
    assert [tuple(o.shape) for o in outs] == [(2, 32, 16, 32), (2, 32, 8, 16), (2, 32, 4, 8), (2, 32, 2, 4)]
    assert len(fpn.output) == 3 and len(fpn.extra) == 1


def test_first_stride_4_gives_levels_4_8_16_that_stage_4_still_reaches():
    """At first_stride 4 the ResNet returns all four stages; the FPN's three outputs are strides
    4, 8 and 16, and stride 32 enters them through the top-down sum (it has no output conv)."""
    torch.manual_seed(0)
    net = ResNet(18, 16, first_stride=4).eval()
    stages = net(torch.randn(1, 3, 128, 256))
    assert net.out_channels == [16, 32, 64, 128]
    assert [tuple(f.shape[1:]) for f in stages] == [(16, 32, 64), (32, 16, 32), (64, 8, 16), (128, 4, 8)]
    fpn = FPN(net.out_channels, 32, levels=3).eval()
    with torch.no_grad():
        outs = fpn(stages)
        assert [tuple(o.shape) for o in outs] == [(1, 32, 32, 64), (1, 32, 16, 32), (1, 32, 8, 16)]
        assert len(fpn.output) == 3 and len(fpn.extra) == 0 and len(fpn.lateral) == 4
        moved = fpn([*stages[:3], stages[3] + 1.0])
    assert all((a - b).abs().max() > 1e-4 for a, b in zip(outs, moved))  # stage 4 reaches every level
    # its first three stages are those of the default ResNet with the same weights
    default = ResNet(18, 16).eval()
    default.load_state_dict(net.state_dict())
    with torch.no_grad():
        x = torch.randn(1, 3, 128, 256)
        assert all(torch.equal(a, b) for a, b in zip(default(x), net(x)[1:]))


def test_local_weights_round_trip_and_mismatch_is_reported(tmp_path):
    a, b = ResNet(18, 16), ResNet(18, 16)
    path = tmp_path / "r18.pth"
    torch.save({"state_dict": {**a.state_dict(), "fc.weight": torch.zeros(10, 128)}}, path)
    assert b.load_local_weights(path) == []
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    with pytest.raises(ValueError, match="do not fit this ResNet"):
        ResNet(18, 32).load_local_weights(path)
    with pytest.raises(ValueError, match="not found"):
        b.load_local_weights(tmp_path / "missing.pth")


@pytest.mark.parametrize("kwargs,message", [({"depth": 20}, "depth must be one of"),
                                            ({"base_width": 12}, "multiple of 8"),
                                            ({"first_stride": 16}, "first_stride must be 4 or 8")])
def test_bad_backbone_configs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ResNet(**kwargs)
