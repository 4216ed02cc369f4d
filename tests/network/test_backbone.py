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
    fpn = FPN(net.out_channels, 32, extra_levels=1)
    outs = fpn(net(torch.randn(2, 3, 128, 256)))
    assert [tuple(o.shape) for o in outs] == [(2, 32, 16, 32), (2, 32, 8, 16), (2, 32, 4, 8), (2, 32, 2, 4)]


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
                                            ({"base_width": 12}, "multiple of 8")])
def test_bad_backbone_configs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ResNet(**kwargs)
