"""The ONNX export: standard operators only, checker, manifest = graphs, parity with PyTorch (a
random-init tiny model and the bundled one), clear errors for bad checkpoints and damaged graphs."""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper

from mcop_edge.export import verify
from mcop_edge.export.to_onnx import ExportConfig, export, model_fingerprint
from mcop_edge.models.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load_model, read_checkpoint, save_checkpoint
from mcop_edge.models.data.reader import SynthDataset
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.dmpg import DMPGConfig
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.manifest import GRAPH_NAMES, ModelError
from mcop_edge.runtime.pipeline import predict_swarm
from mcop_edge.runtime.providers import openvino_unavailable

REPO = Path(__file__).resolve().parents[2]
BUNDLED = REPO / "models" / "zoo" / "tiny"
ORT_TYPES = {"tensor(uint8)": "uint8", "tensor(float)": "float32"}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random-init tiny model whose ξ is low enough that peers transmit (at 0.8 an untrained
    perception map supports no cell, and "with peers" would equal "alone"; at 0.65 the near half of the
    grid is supported and the far half requested)."""
    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    save_checkpoint(path, MCOP(network_config("tiny", dmpg=DMPGConfig(threshold=0.65))).eval(), step=0)
    return path


@pytest.fixture(scope="module")
def exported(checkpoint, val_bench, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "random"
    manifest = export(ExportConfig(checkpoint=str(checkpoint), out=str(out), data=val_bench["out"], parity_frames=1),
                      log=lambda *_: None)
    return out, manifest


def _swarm_parity(model: MCOP, engine: Engine, frame) -> float:
    """Share of identical labels between the graph chain and the torch forward with peers."""
    with torch.no_grad():
        ref = model(torch.from_numpy(frame.images)[None], torch.from_numpy(frame.ego_to_pixel).float()[None],
                    torch.from_numpy(frame.world_from_ego).float()[None],
                    torch.from_numpy(frame.altitude.astype(np.float32))[None])["logits"][0]
    ref_labels = ref.argmax(1).permute(0, 3, 2, 1).numpy()  # [K, X, Y, Z]
    got = predict_swarm(engine, frame.images, frame.ego_to_pixel.astype(np.float32), frame.world_from_ego,
                        frame.altitude)
    return float(np.mean([g["labels"] == r for g, r in zip(got, ref_labels)]))


def test_only_standard_operators_and_4d_grid_sample(exported):
    out, _ = exported
    for name in GRAPH_NAMES:
        model = onnx.load(str(out / f"{name}.onnx"))
        assert {imp.domain for imp in model.opset_import} <= {"", "ai.onnx"}
        assert all(imp.version >= 17 for imp in model.opset_import)
        assert {n.domain for n in model.graph.node} <= {"", "ai.onnx"}, name
        inferred = onnx.shape_inference.infer_shapes(model).graph
        ranks = {v.name: len(v.type.tensor_type.shape.dim) for v in list(inferred.value_info) + list(inferred.input)}
        grid_samples = [n for n in model.graph.node if n.op_type == "GridSample"]
        assert all(ranks[n.input[0]] == 4 for n in grid_samples)
        assert (name == "encoder") == bool(grid_samples)  # deformable attention lives in the encoder
        onnx.checker.check_model(model, full_check=True)
        assert not list(out.glob("*.data")) and not list(out.glob(".export-*"))  # self-contained, no leftovers


def test_manifest_matches_the_graphs(exported):
    out, manifest = exported
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk["graphs"] == manifest["graphs"]
    for name in GRAPH_NAMES:
        spec = manifest["graphs"][name]
        data = (out / spec["file"]).read_bytes()
        assert spec["sha256"] == hashlib.sha256(data).hexdigest() and spec["bytes"] == len(data)
        sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
        for kind, actual in (("inputs", sess.get_inputs()), ("outputs", sess.get_outputs())):
            assert [{"name": a.name, "dtype": ORT_TYPES[a.type], "shape": list(a.shape)} for a in actual] == spec[kind]
        props = {p.key: p.value for p in onnx.load(str(out / spec["file"])).metadata_props}
        assert props["mcop_edge.graph"] == name and props["mcop_edge.preset"] == "tiny"
        assert props["mcop_edge.model_fingerprint"] == manifest["model_fingerprint"]
        assert json.loads(props["mcop_edge.quality"])["threshold"] == 0.65  # the fixture's ξ
        assert [c["name"] for c in json.loads(props["mcop_edge.classes"])][-1] == "free"
    assert manifest["cameras"]["names"] == ["front"] and manifest["cameras"]["image_size"] == [256, 128]
    enc = manifest["graphs"]["encoder"]["inputs"]
    assert enc[0] == {"name": "images", "dtype": "uint8", "shape": [1, 128, 256, 3]}


def test_manifest_names_the_cameras_of_a_dataset_fitted_to_another_image_size(checkpoint, val_bench):
    """A model of another image size reads the data through FittedDataset, as real datasets are read:
    the manifest still takes the dataset's camera names (it once read a synth-only index)."""
    from mcop_edge.export.to_onnx import _metadata
    from mcop_edge.models.data.source import ModelInput, open_dataset

    model, _ = load_model(checkpoint)
    fitted = open_dataset(val_bench["out"], split="val", fit=ModelInput((320, 160), model.cfg.output_grid))
    assert type(fitted).__name__ == "FittedDataset"
    meta = _metadata(model, ExportConfig(checkpoint=str(checkpoint), out="unused"), fitted)
    assert meta["cameras"]["names"] == ["front"]


def test_parity_report_within_tolerance(exported):
    _, manifest = exported
    p = manifest["parity"]
    assert len(p["stage"]) == 2 + 4  # two random inputs (one with no query in view), 4 UAVs of one val frame
    assert p["stage"]["random, cameras seeing no query"]["label_agreement"] >= 0.999
    assert p["worst_stage"]["bev_feat_rel_err"] < 1e-4 and p["worst_stage"]["logits_rel_err"] < 1e-4
    assert p["worst_stage"]["label_agreement"] >= 0.999
    assert p["worst_chain"]["collaborative_label_agreement"] >= 0.999
    assert p["worst_chain"]["cells_agreement"] >= 0.999
    assert p["worst_chain"]["cells_sent"] > 50  # the collaborative parity is not vacuous
    assert p["worst_chain"]["collaborative_logits_rel_err"] < 1e-3
    assert p["worst_chain"]["alone_logits_rel_err"] < 1e-4
    assert p["worst_stage"]["quality_abs_err"] < 1e-4 and p["worst_stage"]["support_agreement"] >= 0.999


def test_graph_chain_equals_torch_forward(exported, checkpoint, val_bench):
    out, _ = exported
    model, _ = load_model(checkpoint)
    frame = SynthDataset(val_bench["out"], split="val")[0]
    assert _swarm_parity(model, Engine(out), frame) >= 0.999


def test_fusion_labels_and_confidence_are_those_of_its_logits(exported):
    """labels [X, Y, Z] are the argmax and confidence the softmax probability of the logits
    [classes, Z, Y, X] the same run returns (numpy here, the graph reduces them in its own way)."""
    engine = Engine(exported[0], EngineOptions(warmup=False))
    rng = np.random.default_rng(5)
    occ = rng.standard_normal((64, 4, 32, 32)).astype(np.float32)
    cells = rng.random((32, 32)) < 0.5
    received = rng.standard_normal((8, 32, 32)).astype(np.float32) * cells
    got = engine.fuse(occ, received, cells, ("labels", "confidence", "logits"))
    logits = got["logits"].astype(np.float64)
    assert logits.shape == (7, 16, 64, 64) and got["labels"].shape == got["confidence"].shape == (64, 64, 16)
    e = np.exp(logits - logits.max(0))
    p = e / e.sum(0)  # softmax over the classes
    assert np.array_equal(got["labels"], logits.argmax(0).transpose(2, 1, 0).astype(np.uint8))
    assert np.abs(got["confidence"] - p.max(0).transpose(2, 1, 0)).max() < 1e-6
    assert got["confidence"].min() >= 1 / 7 - 1e-6 and got["confidence"].max() <= 1 + 1e-6


def test_bundled_model_graphs_match_its_checkpoint(val_bench):
    model, _ = load_model(BUNDLED / "model.pt")
    engine = Engine(BUNDLED)
    assert engine.manifest.fingerprint == model_fingerprint(model)
    assert engine.manifest.raw["parity"]["worst_chain"]["collaborative_label_agreement"] >= 0.999
    from mcop_edge.models.data.source import ModelInput, open_dataset

    # the benchmark's frames fitted to the model's image size, as eval and the daemon fit them
    ds = open_dataset(val_bench["out"], split="train", fit=ModelInput.of(model.cfg))
    frame = ds.load(*ds.keys[0])
    assert _swarm_parity(model, engine, frame) >= 0.999


def test_check_graph_rejects_contrib_ops_and_5d_grid_sample(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 2, 2, 2])
    g5 = helper.make_tensor_value_info("g", TensorProto.FLOAT, [1, 2, 2, 2, 3])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 2, 2, 2])
    five_d = helper.make_model(helper.make_graph([helper.make_node("GridSample", ["x", "g"], ["y"])], "g5",
                                                 [x, g5], [y]), opset_imports=[helper.make_opsetid("", 20)])
    onnx.save(five_d, tmp_path / "five.onnx")
    with pytest.raises(verify.ExportError, match="4-D GridSample"):
        verify.check_graph(tmp_path / "five.onnx")
    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [2])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [2])
    contrib = helper.make_model(helper.make_graph([helper.make_node("FastGelu", ["a"], ["b"], domain="com.microsoft")],
                                                  "c", [a], [b]),
                                opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])
    onnx.save(contrib, tmp_path / "contrib.onnx")
    with pytest.raises(verify.ExportError, match="non-standard operators"):
        verify.check_graph(tmp_path / "contrib.onnx")


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_damaged_graphs_and_manifests_give_clear_errors(exported, tmp_path):
    out, _ = exported
    m = _copy(out, tmp_path / "truncated")
    data = (m / "fusion.onnx").read_bytes()
    (m / "fusion.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="fusion.onnx has sha256 .* damaged"):
        Engine(m)
    with pytest.raises(ModelError, match="onnxruntime cannot load .*fusion.onnx"):
        Engine(m, EngineOptions(check_sha256=False))
    (m / "fusion.onnx").unlink()
    with pytest.raises(ModelError, match="fusion graph .* not found"):
        Engine(m)
    m2 = _copy(out, tmp_path / "manifest")
    (m2 / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        Engine(m2)
    raw = json.loads((out / "manifest.json").read_text())
    (m2 / "manifest.json").write_text(json.dumps({**raw, "format": "mcop-edge-manifest/9"}))
    with pytest.raises(ModelError, match="this version reads mcop-edge-manifest/1"):
        Engine(m2)
    del raw["graphs"]["mask"]
    (m2 / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ModelError, match="missing field 'mask'"):
        Engine(m2)
    with pytest.raises(ModelError, match="manifest.json not found"):
        Engine(tmp_path)
    with pytest.raises(ModelError, match="unknown execution provider 'NoSuchExecutionProvider'; choose cpu"):
        Engine(out, EngineOptions(providers=("NoSuchExecutionProvider",)))


def test_engine_validates_inputs(exported):
    engine = Engine(exported[0])
    e2p = np.eye(4, dtype=np.float32)[None]
    with pytest.raises(ValueError, match="images.*shape"):
        engine.encode(np.zeros((1, 64, 64, 3), np.uint8), e2p)
    with pytest.raises(ValueError, match="must be uint8"):
        engine.encode(np.zeros((1, 128, 256, 3), np.float32), e2p)
    with pytest.raises(ValueError, match="NaN"):
        engine.encode(np.zeros((1, 128, 256, 3), np.uint8), e2p * np.nan)
    with pytest.raises(ValueError, match="altitude"):
        engine.mask(np.zeros((8, 32, 32), np.float32), -3.0)
    with pytest.raises(ValueError, match="no output"):
        engine.fuse(np.zeros((64, 4, 32, 32), np.float32), np.zeros((8, 32, 32), np.float32), np.zeros((32, 32)),
                    outputs=("probabilities",))


def test_failed_export_keeps_the_previous_one(exported, checkpoint, tmp_path, monkeypatch):
    out = _copy(exported[0], tmp_path / "model")
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    from mcop_edge.export.graphs import MaskGraph

    def doubled_altitude(self, bev_feat, altitude):  # a broken mask graph: the other graphs are right
        out = self.model.mask(bev_feat[None], altitude * 2)
        return out["quality"][0], out["support"][0].to(torch.uint8), out["request"][0].to(torch.uint8)

    monkeypatch.setattr(MaskGraph, "forward", doubled_altitude)
    with pytest.raises(verify.ExportError, match="parity failed: quality_abs_err"):
        export(ExportConfig(checkpoint=str(checkpoint), out=str(out)), log=lambda *_: None)
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before


def _cli(*args, script=False):
    cmd = [sys.executable, str(REPO / "export" / "to_onnx.py")] if script else [sys.executable, "-m",
                                                                                "mcop_edge.service.cli", "export"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


class _Payload:
    """What a hostile checkpoint could carry: unpickling it calls a function of the attacker's choice."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def test_a_checkpoint_cannot_run_code(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "config": {}, "model": {}, "payload": _Payload(marker)}, evil)
    with pytest.raises(CheckpointError, match="cannot be read safely"):
        read_checkpoint(evil)
    assert not marker.exists()
    torch.load(evil, weights_only=False)  # what loading it the old way did
    assert marker.exists()


def test_cli_errors(checkpoint, tmp_path):
    other = tmp_path / "other.pt"
    torch.save({"format": "mcop-edge-checkpoint/0", "model": {}}, other)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    out = tmp_path / "out"
    cases = [(["--checkpoint", str(tmp_path / "missing.pt")], "not found"),
             (["--checkpoint", str(other)], "this version reads mcop-edge-checkpoint/1"),
             (["--checkpoint", str(tmp_path / "junk.pt")], "cannot be read"),
             (["--checkpoint", str(checkpoint), "--opset", "13"], "opset must be in 17..20"),
             (["--checkpoint", str(checkpoint), "--int8"], "--int8 needs --data"),
             # regression: --fp16 without --data wrote the graphs, then died on a KeyError in the report
             (["--checkpoint", str(checkpoint), "--fp16"], "--fp16 needs --data"),
             (["--checkpoint", str(checkpoint), "--parity-frames", "0"], "positive integer")]
    for args, message in cases:
        r = _cli(*args, "--out", str(out))
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert not out.exists()


def test_script_exports_and_prints_the_report(checkpoint, tmp_path):
    r = _cli("--checkpoint", str(checkpoint), "--out", str(tmp_path / "m"), "--json", str(tmp_path / "r.json"),
             script=True)
    assert r.returncode == 0, r.stderr
    assert "parity (worst of 2 inputs)" in r.stdout and "mcop-edge serve --models" in r.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["export"]["opset"] == 17 and sorted(p.name for p in (tmp_path / "m").iterdir()) == [
        "encoder.onnx", "fusion.onnx", "fusion.openvino.onnx", "manifest.json", "mask.onnx"]


@pytest.mark.parametrize("precision", ["int8", "fp16"])
def test_reduced_precision_exports_of_the_bundled_model_keep_its_labels(precision, val_bench, tmp_path):
    """int8 (QDQ convolutions) and fp16 graphs of the trained model: standard operators, loadable on
    the CPU provider, and ≥ 95 % (int8) / ≥ 99 % (fp16) of the labels of the fp32 graphs, which a
    constant predictor does not reach."""
    out = tmp_path / precision
    manifest = export(ExportConfig(checkpoint=str(BUNDLED / "model.pt"), out=str(out), data=val_bench["out"],
                                   precision=precision, parity_frames=1, calibration_frames=1, eval_frames=1),
                      log=lambda *_: None)
    assert manifest["precision"] == precision
    ops = manifest["structure"]["encoder"]["ops"]
    if precision == "int8":
        assert ops.get("QuantizeLinear", 0) > 10 and ops.get("DequantizeLinear", 0) > 10
    else:
        assert "QuantizeLinear" not in ops
    check = manifest["precision_check"]
    assert check["runs_on_cpu"]
    assert check["label_agreement_with_fp32"] >= (0.95 if precision == "int8" else 0.99), check
    assert abs(check["miou_alone"] - check["miou_alone_fp32"]) < 3.0, check
    engine = Engine(out)  # loads and matches its manifest
    assert engine.manifest.precision == precision
    assert "provider_graphs" not in manifest and not (out / "fusion.openvino.onnx").exists()  # fp32 only


def test_openvino_gets_the_reference_fusion_graph_checked_like_the_others(exported, tmp_path):
    out, manifest = exported
    spec = manifest["provider_graphs"]["OpenVINOExecutionProvider"]["fusion"]
    assert spec["file"] == "fusion.openvino.onnx" and (out / spec["file"]).is_file()
    assert spec["inputs"] == manifest["graphs"]["fusion"]["inputs"]
    worst = manifest["parity"]["provider_graphs"]["OpenVINOExecutionProvider"]["worst_stage"]
    assert worst["logits_rel_err"] < 1e-4 and worst["label_agreement"] >= 0.999
    cpu = Engine(out, EngineOptions(warmup=False))
    ov_form = Engine(out, EngineOptions(warmup=False, graphs_for="OpenVINOExecutionProvider"))
    assert cpu.files["fusion"] == "fusion.onnx" and ov_form.files["fusion"] == "fusion.openvino.onnx"
    rng = np.random.default_rng(0)
    occ = rng.standard_normal((64, 4, 32, 32)).astype(np.float32)
    received, cells = rng.standard_normal((8, 32, 32)).astype(np.float32), rng.random((32, 32)) < 0.5
    a = cpu.fuse(occ, received * cells, cells, ("logits",))["logits"]
    b = ov_form.fuse(occ, received * cells, cells, ("logits",))["logits"]
    assert verify.rel_err(b, a) < 1e-5
    m = _copy(out, tmp_path / "bad")  # a provider's graph must stand in for the graph exactly
    raw = json.loads((m / "manifest.json").read_text())
    raw["provider_graphs"]["OpenVINOExecutionProvider"]["fusion"]["inputs"] = raw["graphs"]["mask"]["inputs"]
    (m / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ModelError, match="differs from graphs.fusion in its inputs or outputs"):
        Engine(m)
    raw["provider_graphs"] = {"OpenVINOExecutionProvider": {"decoder": manifest["graphs"]["fusion"]}}
    (m / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(ModelError, match="unknown graphs"):
        Engine(m)


def test_openvino_provider_matches_the_cpu_provider_in_f32():
    reason = openvino_unavailable()
    if reason:  # the plugin is installed everywhere; only some processors get a device from it
        pytest.skip(reason)
    cpu = Engine(BUNDLED, EngineOptions(warmup=False))
    ov = Engine(BUNDLED, EngineOptions(providers=("openvino",), warmup=False))
    assert ov.providers[0] == "OpenVINOExecutionProvider" and ov.files["fusion"] == "fusion.openvino.onnx"
    W, H = cpu.manifest.raw["cameras"]["image_size"]
    f = 152.5 * W / 256  # the tiny rig's focal length at the bundled model's image size
    rig = np.array([[[f, 0, (W - 1) / 2, 0], [0, f, (H - 1) / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]]], np.float32)
    rig = rig @ np.array([[1, 0, 0, 0], [0, 0, -1, 55.0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float32)  # looking ahead
    images = np.random.default_rng(1).integers(0, 256, (1, H, W, 3), dtype=np.uint8)
    a, b = cpu.encode(images, rig), ov.encode(images, rig)
    assert verify.rel_err(b["occ_feat"], a["occ_feat"]) < 1e-4
    fa = cpu.fuse(a["occ_feat"], np.zeros((8, 32, 32), np.float32), np.zeros((32, 32), bool), ("labels", "logits"))
    fb = ov.fuse(a["occ_feat"], np.zeros((8, 32, 32), np.float32), np.zeros((32, 32), bool), ("labels", "logits"))
    assert verify.rel_err(fb["logits"], fa["logits"]) < 1e-4 and (fa["labels"] == fb["labels"]).mean() > 0.999


def test_every_reported_figure_is_gated():
    stage = {"occ_feat_rel_err": 0.0, "bev_feat_rel_err": 0.0, "quality_abs_err": 0.0, "support_agreement": 1.0,
             "logits_rel_err": 0.0, "label_agreement": 1.0}
    chain = {"alone_logits_rel_err": 0.0, "alone_label_agreement": 1.0, "collaborative_logits_rel_err": 0.0,
             "collaborative_label_agreement": 1.0, "cells_agreement": 1.0, "cells_sent": 10}
    assert verify.parity_failures(stage, chain) == []
    broken = {"bev_feat_rel_err": 1e-3, "logits_rel_err": 1e-3, "quality_abs_err": 0.01, "support_agreement": 0.99,
              "label_agreement": 0.99}
    for k, v in broken.items():
        fails = verify.parity_failures({**stage, k: v}, chain)
        assert len(fails) == 1 and fails[0].startswith(k), (k, fails)
    broken = {"alone_logits_rel_err": 1e-3, "collaborative_logits_rel_err": 2e-3, "alone_label_agreement": 0.99,
              "collaborative_label_agreement": 0.99, "cells_agreement": 0.99}
    for k, v in broken.items():
        fails = verify.parity_failures(stage, {**chain, k: v})
        assert len(fails) == 1 and fails[0].startswith(k), (k, fails)
    assert verify.parity_failures(stage, {**chain, "collaborative_logits_rel_err": 5e-4}) == []  # fp16 on the wire
