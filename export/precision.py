"""Reduced-precision variants of verified fp32 graphs, and what they cost in accuracy.

- int8: onnxruntime static quantisation in QDQ form (QuantizeLinear / DequantizeLinear, standard
  ONNX) of the convolutions of the encoder and the fusion graph, per-channel weights, activation
  ranges calibrated on train frames of the benchmark. Matrix products stay fp32: one of them
  projects voxel anchors through `ego_to_pixel`, where 8 bits would move points by pixels. The
  mask graph (two small convolutions) stays fp32.
- fp16: weights and activations in half precision with fp32 inputs and outputs, for GPU execution
  providers (it also loads on the CPU provider, which is where the export checks it).

Both report the mIoU of the fp32 and the reduced graphs on the same validation frames.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnx

from mcop_edge.models.data.source import ModelInput, open_dataset
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.miou import OccupancyMetrics
from mcop_edge.runtime.pipeline import encode_swarm, exchange, predict_swarm

QUANTIZED_GRAPHS = ("encoder", "fusion")


def convert(folder: Path, cfg, meta: dict, io: dict, log=print) -> dict:
    """Replace the fp32 graphs in `folder` (verified, with a manifest) by `cfg.precision` ones;
    returns the accuracy check."""
    reference = Engine(folder, EngineOptions(warmup=False))
    fp32 = {name: folder / f"{name}.fp32.onnx" for name in QUANTIZED_GRAPHS}
    for name, path in fp32.items():
        (folder / f"{name}.onnx").replace(path)
    if cfg.precision == "int8":
        train = open_dataset(cfg.data, split="train", fit=_model_input(reference))
        feeds = _calibration_feeds(reference, train, cfg.calibration_frames)
        for name, path in fp32.items():
            _quantize_int8(path, folder / f"{name}.onnx", feeds[name])
        log(f"int8: quantized the convolutions of {', '.join(QUANTIZED_GRAPHS)} "
            f"(calibrated on {cfg.calibration_frames} train swarm frames)")
    else:
        from onnxruntime.transformers.float16 import convert_float_to_float16

        for name, path in fp32.items():
            half = convert_float_to_float16(onnx.load(str(path)), keep_io_types=True)
            onnx.save(_toposorted(half), str(folder / f"{name}.onnx"))
        log(f"fp16: converted {', '.join(QUANTIZED_GRAPHS)} (inputs and outputs stay float32)")
    for path in fp32.values():
        path.unlink()
    try:
        reduced = Engine(folder, EngineOptions(warmup=False, check_sha256=False))
    except ValueError as e:
        return {"runs_on_cpu": False, "detail": str(e)}
    # export() refuses a reduced precision without data
    val = open_dataset(cfg.data, split="val", fit=_model_input(reference))
    return {"runs_on_cpu": True, **_accuracy(reference, reduced, val, cfg.eval_frames)}


def _toposorted(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph's nodes in dependency order (the fp16 converter appends its input casts last)."""
    g = model.graph
    ready = {i.name for i in g.input} | {t.name for t in g.initializer} | {""}
    pending, ordered = list(g.node), []
    while pending:
        rest = [n for n in pending if not set(n.input) <= ready]
        done = [n for n in pending if set(n.input) <= ready]
        if not done:
            raise ValueError(f"graph has a cycle or a dangling input near {rest[0].name!r}")
        for n in done:
            ordered.append(n)
            ready |= set(n.output)
        pending = rest
    del g.node[:]
    g.node.extend(ordered)
    return model


def _calibration_feeds(engine: Engine, ds, frames: int) -> dict[str, list[dict]]:
    """Inputs of the encoder and the fusion graph over the first `frames` train swarm frames (the
    fusion sees what the fp32 swarm would send it)."""
    enc, fus = [], []
    step = max(1, len(ds.keys) // frames)
    for scene, frame in ds.keys[::step][:frames]:
        f = ds.load(scene, frame)
        e2p = f.ego_to_pixel.astype(np.float32)
        nodes, frames = encode_swarm(engine, f.images, e2p, f.world_from_ego, f.altitude)
        for k, (ego, got) in enumerate(zip(frames, exchange(nodes, frames))):
            enc.append({"images": f.images[k], "ego_to_pixel": e2p[k]})
            fus.append({"occ_feat": ego.state.occ_feat, "received": got.received,
                        "received_mask": got.mask.astype(np.uint8)})
    return {"encoder": enc, "fusion": fus}


def _quantize_int8(src: Path, dst: Path, feeds: list[dict]) -> None:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(feeds)

        def get_next(self):
            return next(self.it, None)

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the quantizer logs a generic "consider pre-processing" warning per graph
    try:
        quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"],
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
    finally:
        root.setLevel(level)


def _accuracy(reference: Engine, reduced: Engine, val, frames: int) -> dict:
    scores = {key: OccupancyMetrics() for key in ("alone_fp32", "alone", "collab_fp32", "collab")}
    same, total = 0, 0
    for scene, frame in val.keys[:frames]:
        f = val.load(scene, frame)
        args = (f.images, f.ego_to_pixel.astype(np.float32), f.world_from_ego, f.altitude)
        for collaborate, key in ((False, "alone"), (True, "collab")):
            mask = f.mask_swarm if collaborate else f.mask_camera
            ref = predict_swarm(reference, *args, collaborate=collaborate, outputs=("labels",))
            got = predict_swarm(reduced, *args, collaborate=collaborate, outputs=("labels",))
            for k in range(f.num_uavs):
                scores[f"{key}_fp32"].update(ref[k]["labels"], f.semantics[k], mask[k])
                scores[key].update(got[k]["labels"], f.semantics[k], mask[k])
                same += int((ref[k]["labels"] == got[k]["labels"]).sum())
                total += ref[k]["labels"].size
    out = {f"miou_{k}": 100.0 * s.summary()["miou"] for k, s in scores.items()}
    return {"frames": min(frames, len(val.keys)), **out, "label_agreement_with_fp32": same / max(total, 1)}


def _model_input(engine: Engine) -> ModelInput:
    """The image size and grid the exported graphs take, from their manifest."""
    m = engine.manifest
    return ModelInput(tuple(m.image_size), m.grid)
