"""The wire in training (models/network/wire.py) against the codec and the budget rule the drone runs."""

import numpy as np
import pytest
import torch

from mcop_edge.models.network.dmpg import DMPGConfig
from mcop_edge.models.network.wire import FP16_WIRE, WireConfig, keep_best, round_fp16, round_int8, transmit
from mcop_edge.runtime import codec
from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.collab import apply_budget


def selection(seed=0, C=8, Y=16, X=16, share=0.3):
    g = torch.Generator().manual_seed(seed)
    cells = torch.rand(Y, X, generator=g) < share
    feats = torch.randn(C, Y, X, generator=g) * 3 * cells
    return feats, cells


@pytest.mark.parametrize("dtype", ["fp16", "int8"])
def test_rounding_equals_what_the_codec_delivers(dtype):
    feats, cells = selection()
    wire = round_int8(feats) if dtype == "int8" else round_fp16(feats)
    blob = codec.decode_blob(codec.encode_blob(feats.numpy(), cells.numpy(), 1, 2, 5, dtype))
    assert np.allclose(wire.numpy(), blob.dense(), rtol=0, atol=1e-6)
    assert not torch.equal(wire, feats)  # it does round


def test_rounding_passes_the_gradient_straight_through():
    feats, cells = selection()
    x = feats.clone().requires_grad_(True)
    (round_int8(x) * 2 + round_fp16(x)).sum().backward()
    assert torch.equal(x.grad, torch.full_like(x, 3.0))


def test_trimming_keeps_the_cells_the_drone_keeps():
    feats, cells = selection(seed=1)
    quality = torch.rand(cells.shape, generator=torch.Generator().manual_seed(2))
    budget = blob_bytes(int(cells.sum()) // 3, 8, cells.numel())
    want = apply_budget(cells.numpy(), quality.numpy(), 8, budget)
    from mcop_edge.runtime.blob_size import cells_within

    got = keep_best(cells, quality, cells_within(budget, 8, cells.numel()))
    assert np.array_equal(got.numpy(), want) and 0 < got.sum() < cells.sum()


def test_transmit_drops_trims_and_rounds_at_the_configured_shares():
    torch.manual_seed(0)
    feats, cells = selection(seed=3)
    B = 400
    f, c = feats.expand(B, -1, -1, -1), cells.expand(B, -1, -1)
    quality = torch.rand(B, *cells.shape)
    out_f, out_c = transmit(f, c, quality, WireConfig(int8_share=0.5, trim_share=0.3, drop_share=0.2))
    n = int(cells.sum())
    sent = out_c.flatten(1).sum(1)
    dropped = (sent == 0).float().mean()
    trimmed = ((sent > 0) & (sent < n)).float().mean()
    assert 0.12 < dropped < 0.3  # 0.2, plus trims to an empty blob
    assert 0.15 < trimmed < 0.32  # 0.3 of the 0.8 not dropped, less those trimmed to nothing
    assert (out_c <= c).all()  # only selected cells, never new ones
    assert torch.equal(out_f * ~out_c[:, None], torch.zeros_like(out_f))
    kept = sent == n
    assert not torch.equal(out_f[kept], f[kept]) and torch.allclose(out_f[kept], f[kept], atol=0.1)


def test_the_fp16_wire_only_rounds():
    from mcop_edge.models.network.mcop import MCOP
    from tests.network.test_mcop import micro, swarm_batch

    torch.manual_seed(0)
    model = MCOP(micro(dmpg=DMPGConfig(mode="full"))).eval()
    b = swarm_batch()
    args = (b["images"], b["ego_to_pixel"], b["world_from_ego"], b["altitude"], True)
    with torch.no_grad():
        plain, wired = model(*args), model(*args, FP16_WIRE)
    assert torch.equal(plain["transmitted_cells"], wired["transmitted_cells"])
    assert torch.equal(wired["transmitted"], plain["transmitted"].half().float())
    assert not torch.equal(plain["logits"], wired["logits"])


@pytest.mark.parametrize("name", ["int8_share", "trim_share", "drop_share"])
def test_shares_outside_zero_to_one_are_refused(name):
    with pytest.raises(ValueError, match=name):
        WireConfig(**{name: 1.5})


def test_training_mode_sends_through_the_wire():
    from mcop_edge.models.network.mcop import MCOP
    from tests.network.test_mcop import micro, swarm_batch

    torch.manual_seed(0)
    model = MCOP(micro(dmpg=DMPGConfig(mode="full")))
    model.train()
    b = swarm_batch()
    args = (b["images"], b["ego_to_pixel"], b["world_from_ego"], b["altitude"], True)
    assert model(*args)["transmitted_cells"].any()
    assert not model(*args, WireConfig(drop_share=1.0))["transmitted_cells"].any()
