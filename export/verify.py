"""What the export proves about its graphs: only standard operators (no 4-D-only runtime would
choke), `onnx.checker` passes, and onnxruntime computes what PyTorch computes — stage by stage on
the same inputs, and the whole chain (encoder → mask → selection in runtime/ → fusion) against the
training forward on the same swarm frame.

Relative error of a tensor = max |onnx − torch| / max |torch| (the error on the tensor's own scale;
an element-wise ratio is meaningless where the reference crosses zero).
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import torch

from mcop_edge.models.data.frame import SwarmFrame
from mcop_edge.models.network.mcop import MCOP, labels_xyz
from mcop_edge.models.network.wire import FP16_WIRE
from mcop_edge.runtime import geometry as geo
from mcop_edge.runtime.engine import Engine
from mcop_edge.runtime.pipeline import predict_swarm

ALLOWED_DOMAINS = ("", "ai.onnx")
REL_TOL = 1e-4  # max relative error of bev_feat and fusion logits (fp32), and of the chain's alone
# the chain's logits with peers: both sides round the blobs to fp16, and fp32 noise moves a few
# values across an fp16 rounding step (measured 1e-5 to 3e-5 on the bundled model)
WIRE_REL_TOL = 1e-3
QUALITY_TOL = 1e-4  # max absolute error of the mask graph's quality (in [0, 1])
LABEL_AGREEMENT = 0.999  # share of voxel labels, support cells and transmitted cells that must be identical


class ExportError(RuntimeError):
    """The graphs do not satisfy what the export promises (operators, checker, parity)."""


# ---- structure --------------------------------------------------------------------------------
def check_graph(path: str | Path) -> dict:
    """onnx.checker (full), operator domains, 4-D GridSample only. Returns {"nodes", "ops"}."""
    model = onnx.load(str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ExportError(f"{path}: onnx.checker failed: {e}") from None
    ops = Counter()
    bad = []
    for node in _all_nodes(model.graph):
        ops[node.op_type] += 1
        if node.domain not in ALLOWED_DOMAINS:
            bad.append(f"{node.domain}::{node.op_type}")
    if bad:
        raise ExportError(f"{path}: non-standard operators {sorted(set(bad))}; only the ai.onnx domain is allowed")
    for imp in model.opset_import:
        if imp.domain not in ALLOWED_DOMAINS:
            raise ExportError(f"{path}: imports operator set domain {imp.domain!r}")
    ranks = _ranks(model)
    for node in _all_nodes(model.graph):
        if node.op_type == "GridSample" and ranks.get(node.input[0]) != 4:
            raise ExportError(f"{path}: GridSample {node.name!r} has a rank-{ranks.get(node.input[0])} input; "
                              "only 4-D GridSample is portable (TensorRT, OpenVINO)")
    return {"nodes": sum(ops.values()), "ops": dict(sorted(ops.items()))}


def _all_nodes(graph: onnx.GraphProto):
    for node in graph.node:
        yield node
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _all_nodes(attr.g)
            for g in attr.graphs:
                yield from _all_nodes(g)


def _ranks(model: onnx.ModelProto) -> dict[str, int]:
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=False)
    g = inferred.graph
    ranks = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        if vi.type.tensor_type.HasField("shape"):
            ranks[vi.name] = len(vi.type.tensor_type.shape.dim)
    for init in g.initializer:
        ranks[init.name] = len(init.dims)
    return ranks


# ---- numerical parity -------------------------------------------------------------------------
def rel_err(actual: np.ndarray, ref: np.ndarray) -> float:
    scale = float(np.abs(ref).max()) if ref.size else 0.0
    return float(np.abs(actual.astype(np.float64) - ref.astype(np.float64)).max() / max(scale, 1e-12))


def synthetic_rig(model: MCOP, altitude: float = 55.0, pitch_down_deg: float = 50.0,
                  hfov_deg: float = 90.0) -> np.ndarray:
    """ego_to_pixel [N, 4, 4] of N cameras spread in yaw on a level UAV at `altitude` (for random
    inputs that still look at the grid)."""
    W, H = model.cfg.image_size
    N = model.cfg.num_cameras
    K = geo.intrinsics(W, H, math.radians(hfov_deg))
    mats = []
    for i in range(N):
        ego_from_cam = geo.rigid(geo.camera_mount(2 * math.pi * i / N, math.radians(pitch_down_deg)),
                                 np.array([0.0, 0.0, altitude]))
        mats.append(geo.ego_to_pixel(K, geo.invert_rigid(ego_from_cam)))
    return np.array(mats, dtype=np.float32)


def sky_rig(model: MCOP, altitude: float = 55.0) -> np.ndarray:
    """ego_to_pixel [N, 4, 4] of cameras pitched 60° up: no voxel query is in view (the encoder's
    compacted attention then samples nothing, a shape the graphs must still run)."""
    return synthetic_rig(model, altitude, pitch_down_deg=-60.0)


def stage_parity(model: MCOP, engine: Engine, images: np.ndarray, ego_to_pixel: np.ndarray, altitude: float,
                 rng: np.random.Generator) -> dict:
    """Each graph against its torch stage on identical inputs (fusion gets the torch encoder's
    occ_feat and a random received map over a random half of the cells)."""
    with torch.no_grad():
        ref = model.encode(torch.from_numpy(images)[None], torch.from_numpy(ego_to_pixel)[None])
        m_ref = model.mask(ref["bev_feat"], torch.tensor([altitude], dtype=torch.float32))
        occ = ref["occ_feat"][0].numpy()
        bev = ref["bev_feat"][0].numpy()
        received = (rng.standard_normal(bev.shape) * np.abs(bev).mean()).astype(np.float32)
        cells = rng.random(bev.shape[1:]) < 0.5
        received *= cells[None]
        logits_ref = model.fuse(ref["occ_feat"], torch.from_numpy(received)[None], torch.from_numpy(cells)[None])
        labels_ref = labels_xyz(logits_ref[0]).numpy()  # [X, Y, Z]
        logits_ref = logits_ref[0].numpy()  # [classes, Z, Y, X], the graph's layout
    enc = engine.encode(images, ego_to_pixel)
    m = engine.mask(bev, altitude)
    fused = engine.fuse(occ, received, cells, ("labels", "logits"))
    return {
        "occ_feat_rel_err": rel_err(enc["occ_feat"], occ),
        "bev_feat_rel_err": rel_err(enc["bev_feat"], bev),
        "quality_abs_err": float(np.abs(m["quality"] - m_ref["quality"][0].numpy()).max()),
        "support_agreement": float((m["support"] == m_ref["support"][0].numpy()).mean()),
        "logits_rel_err": rel_err(fused["logits"], logits_ref),
        "label_agreement": float((fused["labels"] == labels_ref).mean()),
    }


def chain_parity(model: MCOP, engine: Engine, frame: SwarmFrame) -> dict:
    """The three graphs with the runtime's selection, fp16 blobs and aggregation against
    `MCOP.forward` through the same fp16 wire, on one swarm frame, alone and with peers."""
    args = (torch.from_numpy(frame.images)[None], torch.from_numpy(frame.ego_to_pixel).float()[None],
            torch.from_numpy(frame.world_from_ego).float()[None],
            torch.from_numpy(frame.altitude.astype(np.float32))[None])
    out = {}
    for collaborate in (False, True):
        with torch.no_grad():
            ref = model(*args, collaborate=collaborate, wire=FP16_WIRE)
        labels_ref = labels_xyz(ref["logits"][0]).numpy()  # [K, X, Y, Z]
        logits_ref = ref["logits"][0].numpy()  # [K, classes, Z, Y, X], the graph's layout
        got = predict_swarm(engine, frame.images, frame.ego_to_pixel.astype(np.float32), frame.world_from_ego,
                            frame.altitude, collaborate, outputs=("labels", "logits"))
        labels = np.array([g["labels"] for g in got])
        logits = np.array([g["logits"] for g in got])
        key = "collaborative" if collaborate else "alone"
        out[f"{key}_logits_rel_err"] = rel_err(logits, logits_ref)
        out[f"{key}_label_agreement"] = float((labels == labels_ref).mean())
        if collaborate:
            cells_ref = ref["transmitted_cells"][0].numpy()  # [K·(K-1), Y', X'] in ego-major order
            cells = np.concatenate([g["cells"] for g in got])
            out["cells_agreement"] = float((cells == cells_ref).mean())
            out["cells_sent"] = int(cells.sum())
    return out


def worst(reports: list[dict]) -> dict:
    """Element-wise worst case over several reports (max of errors, min of agreements)."""
    keys = reports[0].keys()
    return {k: (min if "agreement" in k or k == "cells_sent" else max)(r[k] for r in reports) for k in keys}


def parity_failures(stage: dict, chain: dict | None) -> list[str]:
    """What in the worst stage and chain reports breaks a tolerance, as sentences (empty: all pass)."""
    fails = []
    errors = {k: (stage[k], REL_TOL) for k in ("bev_feat_rel_err", "logits_rel_err")}
    if chain is not None:
        errors |= {"alone_logits_rel_err": (chain["alone_logits_rel_err"], REL_TOL),
                   "collaborative_logits_rel_err": (chain["collaborative_logits_rel_err"], WIRE_REL_TOL)}
    for k, (v, tol) in errors.items():
        if not v < tol:
            fails.append(f"{k} {v:.2e} ≥ {tol:.0e}")
    if not stage["quality_abs_err"] < QUALITY_TOL:
        fails.append(f"quality_abs_err {stage['quality_abs_err']:.2e} ≥ {QUALITY_TOL:.0e}")
    agreements = {k: v for k, v in {**stage, **(chain or {})}.items() if k.endswith("agreement")}
    for k, v in agreements.items():
        if not v >= LABEL_AGREEMENT:
            fails.append(f"{k} {v:.5f} < {LABEL_AGREEMENT}")
    return fails
