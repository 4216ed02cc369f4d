"""The decoder's refine block (`decoder_refine`, network/cafi.py): where it sits, that it starts as the
identity, that it is what lets an output voxel see past its parent query cell, that a fine-tune can add
it to a trained model and not drop it. Its exported fusion graph: tests/export/test_runtime_forms.py."""

import pytest
import torch

from mcop_edge.models.checkpoint import save_checkpoint
from mcop_edge.models.network.cafi import CAFI
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.models.train import load_init

from .test_mcop import micro


def _cafi_pair(scale=(4, 2, 2)):
    """The same CAFI weights without and with the refine block (occ 16 ch, received 4 ch, 4 query levels)."""
    torch.manual_seed(0)
    plain = CAFI(16, 4, 4, scale, 8, 8, 8)
    refined = CAFI(16, 4, 4, scale, 8, 8, 8, refine=True)
    missing, unexpected = refined.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("refine.") for k in missing)
    return plain.eval(), refined.eval()


def _inputs(Y=8, X=8):
    g = torch.Generator().manual_seed(1)
    return (torch.randn(1, 16, 4, Y, X, generator=g), torch.randn(1, 4, Y, X, generator=g),
            torch.rand(1, Y, X, generator=g) < 0.5)


@pytest.mark.parametrize("scale, after, seen", [((4, 2, 2), 2, (8, 8, 16, 16)),  # tiny: after the (2, 2, 2) step
                                                 ((8, 2, 2), 2, (8, 8, 16, 16)),  # paper: the same step
                                                 ((2, 1, 1), -1, (8, 4, 8, 8))])  # no x-y upsampling: before all
def test_the_block_sits_where_the_decoder_reaches_the_output_x_y_resolution(scale, after, seen):
    _, refined = _cafi_pair(scale)
    shapes = []
    refined.refine.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[1:])))
    with torch.no_grad():
        out = refined(*_inputs())
    assert refined.refine_after == after and shapes == [seen]  # [C, Z, Y, X] the block sees
    assert out.shape[-3:] == (4 * scale[0], 8 * scale[1], 8 * scale[2])


def test_the_block_starts_as_the_identity():
    plain, refined = _cafi_pair()
    with torch.no_grad():
        assert torch.equal(plain(*_inputs()), refined(*_inputs()))
    refined.train()  # batch statistics too: a zero scale gives zero whatever they are
    plain.train()
    assert torch.equal(plain(*_inputs()), refined(*_inputs()))


def test_only_the_block_lets_an_output_voxel_see_past_its_parent_cell():
    """The transposed convolutions' kernel is their stride: without the block, a change to one query cell
    reaches its own children alone; with it (its scale no longer 0), it also reaches the voxels one
    step around them at the block's grid (tiny: Z/2 × Y × X), and no further."""
    plain, refined = _cafi_pair()
    torch.nn.init.ones_(refined.refine.norm.weight)
    x = torch.randn(1, 8, 4, 8, 8).abs()  # [B, fuse, Z', Y', X'], as after the res block's ReLU
    moved = x.clone()
    moved[0, :, 2, 4, 4] += 5.0  # one query cell

    def changed(cafi):  # [Z, Y, X] output voxels the change reaches
        with torch.no_grad():
            return ((cafi.decode(moved) - cafi.decode(x)).abs().amax(1)[0] > 1e-6)

    def box(z, y, x):
        b = torch.zeros(16, 16, 16, dtype=torch.bool)
        b[z[0]:z[1], y[0]:y[1], x[0]:x[1]] = True
        return b

    children = box((8, 12), (8, 10), (8, 10))  # query z 2 → 8..11 (×4), y and x 4 → 8, 9 (×2)
    around = box((6, 14), (7, 11), (7, 11))  # one step at Z/2 × Y × X: z 3..6 of 8 → 6..13 of 16, y and x ±1
    assert changed(plain).any() and not (changed(plain) & ~children).any()
    assert (changed(refined) & ~children).any() and not (changed(refined) & ~around).any()


def test_a_fine_tune_adds_the_block_to_a_trained_model_and_does_not_drop_it(tmp_path):
    torch.manual_seed(0)
    trained = MCOP(micro()).eval()
    for p in trained.parameters():  # weights no initialisation gives, so a load that misses one would show
        torch.nn.init.normal_(p, std=0.2)
    save_checkpoint(tmp_path / "trained.pt", trained, step=1)
    tuned = MCOP(micro(decoder_refine=True, head_activation="silu"))
    load_init(tuned, str(tmp_path / "trained.pt"))
    tuned.eval()
    trained_silu = MCOP(micro(head_activation="silu")).eval()
    load_init(trained_silu, str(tmp_path / "trained.pt"))
    occ = torch.randn(1, 16, 2, 8, 8)
    received, cells = torch.randn(1, 4, 8, 8), torch.rand(1, 8, 8) < 0.5
    with torch.no_grad():
        assert torch.equal(tuned.fuse(occ, received, cells), trained_silu.fuse(occ, received, cells))

    save_checkpoint(tmp_path / "refined.pt", tuned, step=2)
    with pytest.raises(ValueError, match="decoder_refine: True in .*a fine-tune may add the block, not drop it"):
        load_init(MCOP(micro()), str(tmp_path / "refined.pt"))
    state = torch.load(tmp_path / "trained.pt", weights_only=True)
    del state["model"]["cafi.fuse.0.weight"]  # a weight outside the block missing: refused, as strict loading would
    torch.save(state, tmp_path / "damaged.pt")
    with pytest.raises(ValueError, match=r"do not fit this network \(missing \['cafi.fuse.0.weight'\]"):
        load_init(MCOP(micro(decoder_refine=True)), str(tmp_path / "damaged.pt"))
    state = torch.load(tmp_path / "refined.pt", weights_only=True)
    del state["model"]["cafi.refine.conv.weight"]  # a model trained with the block that lacks its weights
    torch.save(state, tmp_path / "no-block.pt")
    with pytest.raises(ValueError, match=r"missing \['cafi.refine.conv.weight'\]"):
        load_init(MCOP(micro(decoder_refine=True, head_activation="silu")), str(tmp_path / "no-block.pt"))
