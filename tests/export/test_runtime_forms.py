"""The export's runtime forms compute what the training modules compute (export/runtime_forms.py):
on the bundled model, on random models with several cameras and levels, and with cameras that
see no voxel query; and their exported graphs run in onnxruntime on those shapes too."""

import math

import numpy as np
import pytest
import torch

from mcop_edge.export import verify
from mcop_edge.export.runtime_forms import runtime_form
from mcop_edge.models.checkpoint import load_model
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime import geometry as G

BUNDLED = "models/zoo/tiny/model.pt"


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp(min=1e-12))


def _rig(model: MCOP, pitch_down_deg: float, yaw_offset: float = 0.0) -> torch.Tensor:
    W, H = model.cfg.image_size
    K = G.intrinsics(W, H, math.radians(90.0))
    mats = []
    for i in range(model.cfg.num_cameras):
        ego_from_cam = G.rigid(G.camera_mount(yaw_offset + 2 * math.pi * i / model.cfg.num_cameras,
                                              math.radians(pitch_down_deg)), np.array([0.0, 0.0, 55.0]))
        mats.append(G.ego_to_pixel(K, G.invert_rigid(ego_from_cam)))
    return torch.tensor(np.array(mats), dtype=torch.float32)[None]


def _compare(model: MCOP, images: torch.Tensor, e2p: torch.Tensor) -> dict:
    fast = runtime_form(model)
    with torch.no_grad():
        a, b = model.encode(images, e2p), fast.encode(images, e2p)
        C, Yq, Xq = a["bev_feat"].shape[1:]
        received = torch.randn(1, C, Yq, Xq)
        cells = torch.rand(1, Yq, Xq) < 0.5
        la = model.fuse(a["occ_feat"], received * cells[:, None], cells)
        lb = fast.fuse(a["occ_feat"], received * cells[:, None], cells)
    return {"occ": _rel(b["occ_feat"], a["occ_feat"]), "bev": _rel(b["bev_feat"], a["bev_feat"]),
            "logits": _rel(lb, la), "labels": float((la.argmax(1) == lb.argmax(1)).float().mean())}


@pytest.mark.parametrize("pitch", [50.0, 89.0, -60.0])  # oblique, straight down, seeing nothing
def test_bundled_model_runtime_form_equals_reference(pitch):
    model, _ = load_model(BUNDLED)
    W, H = model.cfg.image_size
    images = torch.randint(0, 256, (1, 1, H, W, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    r = _compare(model.eval(), images, _rig(model, pitch))
    assert r["occ"] < 1e-5 and r["bev"] < 1e-5 and r["logits"] < 1e-5, r
    assert r["labels"] > 0.9999, r


@pytest.mark.parametrize("first_stride", [8, 4])
def test_several_cameras_and_levels_runtime_form_equals_reference(first_stride):
    torch.manual_seed(0)
    cfg = network_config("tiny", num_cameras=3, fpn_extra_levels=1, image_size=(192, 96), first_stride=first_stride)
    model = MCOP(cfg).eval()
    for m in model.modules():  # non-trivial sampling offsets and weights
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, std=0.2)
    images = torch.randint(0, 256, (1, 3, 96, 192, 3), dtype=torch.uint8)
    r = _compare(model, images, _rig(model, 40.0, yaw_offset=0.3))
    assert r["occ"] < 1e-5 and r["bev"] < 1e-5 and r["logits"] < 1e-5, r


def test_exported_encoder_runs_when_no_query_is_seen(tmp_path):
    """The compacted attention samples an empty set: onnxruntime must still give the reference."""
    import onnxruntime as ort

    from mcop_edge.export.graphs import graph_io
    from mcop_edge.export.to_onnx import _export_graph

    model, _ = load_model(BUNDLED)
    model.eval()
    io = graph_io(model)
    _export_graph(runtime_form(model), "encoder", io["encoder"], tmp_path / "encoder.onnx", 17)
    session = ort.InferenceSession(str(tmp_path / "encoder.onnx"), providers=["CPUExecutionProvider"])
    W, H = model.cfg.image_size
    images = np.random.default_rng(0).integers(0, 256, (1, H, W, 3), dtype=np.uint8)
    for rig in (verify.sky_rig(model), verify.synthetic_rig(model)):
        occ, _ = session.run(None, {"images": images, "ego_to_pixel": rig})
        with torch.no_grad():
            ref = model.encode(torch.from_numpy(images)[None], torch.from_numpy(rig)[None])["occ_feat"][0]
        assert _rel(torch.from_numpy(occ), ref) < 1e-4


def test_exported_encoder_of_a_first_stride_4_model_equals_the_reference(tmp_path):
    """The pyramid at strides 4, 8, 16 (`first_stride` 4, with the image heads on the stride-8
    level): the runtime form and its graph in onnxruntime compute the reference's features."""
    import onnxruntime as ort

    from mcop_edge.export.graphs import graph_io
    from mcop_edge.export.to_onnx import _export_graph

    torch.manual_seed(0)
    model = MCOP(network_config("tiny", first_stride=4, ray_depth=True, image_classes=True)).eval()
    for m in model.modules():  # non-trivial sampling offsets and weights
        if isinstance(m, torch.nn.Linear):
            torch.nn.init.normal_(m.weight, std=0.2)
    W, H = model.cfg.image_size
    images = torch.randint(0, 256, (1, 1, H, W, 3), dtype=torch.uint8)
    e2p = _rig(model, 45.0)
    with torch.no_grad():
        ref = model.encode(images, e2p)
    assert ref["image_class_logits"].shape[-2:] == (H // 8, W // 8)
    r = _compare(model, images, e2p)
    assert r["occ"] < 1e-5 and r["bev"] < 1e-5 and r["logits"] < 1e-5, r
    _export_graph(runtime_form(model), "encoder", graph_io(model)["encoder"], tmp_path / "encoder.onnx", 17)
    session = ort.InferenceSession(str(tmp_path / "encoder.onnx"), providers=["CPUExecutionProvider"])
    occ, _ = session.run(None, {"images": images[0].numpy(), "ego_to_pixel": e2p[0].numpy()})
    assert _rel(torch.from_numpy(occ), ref["occ_feat"][0]) < 1e-4


def _exported_fusion(model: MCOP, path) -> tuple[dict, float]:
    """Export `model`'s fusion graph (its runtime form) to `path`, and run it in onnxruntime on random
    inputs: (the export's operator check, {"nodes", "ops"}; its logits' relative error to the reference's)."""
    import onnxruntime as ort

    from mcop_edge.export.graphs import graph_io
    from mcop_edge.export.to_onnx import _export_graph

    io = graph_io(model)["fusion"]
    _export_graph(runtime_form(model), "fusion", io, path, 17)
    occ_spec, received_spec, _ = io[0]
    occ, received = torch.randn(occ_spec.shape), torch.randn(received_spec.shape)  # [C, Z', Y', X'], [C_bev, Y', X']
    cells = (torch.rand(received_spec.shape[1:]) < 0.5).to(torch.uint8)
    with torch.no_grad():
        ref = model.fuse(occ[None], received[None], cells[None] > 0)[0]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    logits = session.run(["logits"], {"occ_feat": occ.numpy(), "received": received.numpy(),
                                      "received_mask": cells.numpy()})[0]
    return verify.check_graph(path), _rel(torch.from_numpy(logits), ref)


def test_relu_and_silu_heads_export_without_softplus_and_equal_the_reference(tmp_path):
    """`head_activation` relu or silu: the runtime form keeps the activation (no Log in the fusion
    graph, where the softplus head has one), and onnxruntime computes the reference's logits for
    all three heads."""
    torch.manual_seed(0)
    ops = {}
    for activation in ("relu", "silu", "softplus"):
        model = MCOP(network_config("tiny", head_activation=activation)).eval()
        torch.nn.init.normal_(model.head.mlp[0].bias, std=1.0)  # hidden units on both sides of 0
        checked, err = _exported_fusion(model, tmp_path / f"fusion-{activation}.onnx")
        ops[activation] = set(checked["ops"])
        assert err < 1e-5, activation
    assert "Relu" in ops["relu"] and not {"Log", "Softplus"} & ops["relu"], sorted(ops["relu"])
    assert "Sigmoid" in ops["silu"] and not {"Log", "Softplus"} & ops["silu"], sorted(ops["silu"])
    assert "Log" in ops["softplus"]  # (both have an Exp: the confidence's softmax)


def test_the_decoder_refine_block_exports_and_equals_the_reference(tmp_path):
    """`decoder_refine`: the fusion graph with the block trained away from the identity passes the export's
    operator checks with one Conv more than without it, and onnxruntime computes the reference's logits."""
    torch.manual_seed(0)
    convs = {}
    for refine in (False, True):
        model = MCOP(network_config("tiny", decoder_refine=refine, head_activation="silu")).eval()
        if refine:
            torch.nn.init.normal_(model.cafi.refine.norm.weight, std=1.0)  # the identity at init: move it
        checked, err = _exported_fusion(model, tmp_path / f"fusion-{refine}.onnx")
        convs[refine] = checked["ops"]["Conv"]
        assert err < 1e-5, refine
    assert convs[True] == convs[False] + 1  # the block's convolution, its batch norm folded into it
