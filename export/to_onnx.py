"""Split a trained MCOP checkpoint at the AAR boundary into encoder.onnx, mask.onnx and fusion.onnx,
write manifest.json (docs/ARCHITECTURE.md §4), and prove the graphs compute what PyTorch computes.

    python export/to_onnx.py --checkpoint models/zoo/tiny/model.pt --out models/zoo/tiny/ --data data/tiny

(`mcop-edge export` runs the same.) The graphs are written to a temporary folder inside OUT, checked
(operators, onnx.checker, parity), and only then moved into place, manifest last: a failed export
leaves an earlier one untouched.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import torch

import mcop_edge
from mcop_edge.export import verify
from mcop_edge.export.graphs import GRAPH_MODULES, graph_io
from mcop_edge.export.options import DESCRIPTION, add_arguments
from mcop_edge.export.runtime_forms import runtime_form
from mcop_edge.models.checkpoint import LEGACY_DEFAULTS, CheckpointError, config_to_dict, load_model
from mcop_edge.models.data.reader import DatasetError
from mcop_edge.models.data.source import ModelInput, open_dataset
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime.classes import CLASS_COLORS_RGB, CLASS_NAMES
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.manifest import GRAPH_NAMES, MANIFEST_FILE, MANIFEST_FORMAT, parse_manifest

OPSETS = range(17, 21)  # 17: LayerNormalization; 20 is what torch's exporters know best
# graphs a provider runs faster in the reference form than in the runtime form (docs/EXPORT.md):
# OpenVINO computes the head's Softplus natively (fusion 21 ms vs 27 ms on 2 cores); for a relu or silu
# head it is written too, not measured against the runtime form there (docs/RESULTS.md, 2026-12-24)
REFERENCE_FOR = {"OpenVINOExecutionProvider": ("fusion",)}


@dataclass(frozen=True)
class ExportConfig:
    checkpoint: str
    out: str
    data: str | None = None  # benchmark folder: parity on real frames, int8 calibration and its mIoU change
    opset: int = 17
    simplify: bool = False  # onnxslim
    precision: str = "fp32"  # fp32 | int8 (QDQ, calibrated) | fp16 (for GPU providers)
    parity_frames: int = 2  # swarm frames of the validation split for the parity report
    calibration_frames: int = 8  # swarm frames of the train split for int8 calibration
    eval_frames: int = 10  # validation swarm frames for the int8 / fp16 mIoU change
    seed: int = 0


def model_fingerprint(model: MCOP) -> str:
    """sha256 of the configuration and every weight: two UAVs may exchange BEV features only if equal.
    Training-only settings (field metadata `training_only`) do not change what the model computes
    and are left out, as are fields added since at the value that means their absence."""
    training_only = {f.name for f in dataclasses.fields(model.cfg) if f.metadata.get("training_only")}
    cfg = {k: v for k, v in config_to_dict(model.cfg).items() if k not in training_only}
    cfg = {k: v for k, v in cfg.items() if k not in LEGACY_DEFAULTS or v != LEGACY_DEFAULTS[k]}  # fields added later
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=list).encode())
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def export(cfg: ExportConfig, log=print) -> dict:
    """Export, verify and install the graphs; returns the manifest. ValueError / ExportError on failure."""
    if cfg.opset not in OPSETS:
        raise ValueError(f"opset must be in {OPSETS.start}..{OPSETS.stop - 1}, got {cfg.opset}")
    if cfg.precision not in ("fp32", "int8", "fp16"):
        raise ValueError(f"precision must be fp32, int8 or fp16, got {cfg.precision!r}")
    if cfg.precision == "int8" and not cfg.data:
        raise ValueError("--int8 needs --data: the calibration set and the mIoU check come from the benchmark")
    if cfg.precision == "fp16" and not cfg.data:
        raise ValueError("--fp16 needs --data: the fp16 graphs are checked against fp32 on its validation frames "
                         "(mIoU alone and with peers)")
    start = time.perf_counter()
    model, state = load_model(cfg.checkpoint)
    if model.cfg.line_of_sight:  # a measured lever first (docs/MODEL.md); the graphs do not carry los_feat yet
        raise ValueError(f"{cfg.checkpoint} was trained with --line-of-sight on, which the ONNX graphs do not "
                         "carry yet (docs/MODEL.md, \"Line of sight\"); evaluate it with mcop-edge eval --checkpoint")
    val = _dataset(cfg.data, "val", ModelInput.of(model.cfg)) if cfg.data else None
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out))
    try:
        meta = _metadata(model, cfg, val)
        io = graph_io(model)
        shaped = runtime_form(model)  # the same function, in the shapes onnxruntime runs fast
        for name in GRAPH_NAMES:
            _export_graph(shaped, name, io[name], tmp / f"{name}.onnx", cfg.opset)
            if cfg.simplify:
                _simplify(tmp / f"{name}.onnx")
        variants = {} if cfg.precision != "fp32" else REFERENCE_FOR
        for provider, names in variants.items():
            for name in names:
                _export_graph(model, name, io[name], tmp / _variant_file(name, provider), cfg.opset)
        log(f"exported {', '.join(GRAPH_NAMES)} (opset {cfg.opset}) in {time.perf_counter() - start:.1f} s")
        structure = {name: verify.check_graph(tmp / f"{name}.onnx") for name in GRAPH_NAMES}
        for provider, names in variants.items():
            for name in names:
                structure[_variant_file(name, provider)] = verify.check_graph(tmp / _variant_file(name, provider))
        manifest = _manifest(meta, io, tmp, "fp32", variants)
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1))
        parity = _parity(model, Engine(tmp, EngineOptions(warmup=False)), val, cfg)
        fails = verify.parity_failures(parity["worst_stage"], parity.get("worst_chain"))
        for provider in variants:  # the provider's graphs, checked on the CPU provider
            p = _parity(model, Engine(tmp, EngineOptions(warmup=False, graphs_for=provider)), val, cfg)
            parity.setdefault("provider_graphs", {})[provider] = {k: p[k] for k in ("worst_stage", "worst_chain")
                                                                 if k in p}
            fails += [f"{provider}: {f}" for f in verify.parity_failures(p["worst_stage"], p.get("worst_chain"))]
        if fails:
            raise verify.ExportError("parity failed: " + "; ".join(fails) + f"\n{json.dumps(parity, indent=1)}")
        reduced = None
        if cfg.precision != "fp32":
            from mcop_edge.export import precision

            reduced = precision.convert(tmp, cfg, meta, io, log)
            structure = {name: verify.check_graph(tmp / f"{name}.onnx") for name in GRAPH_NAMES}
            manifest = _manifest(meta, io, tmp, cfg.precision)  # new files: new metadata, sizes and sha256
        manifest["parity"] = {**parity, "rel_tol": verify.REL_TOL, "wire_rel_tol": verify.WIRE_REL_TOL,
                              "quality_tol": verify.QUALITY_TOL, "label_agreement_min": verify.LABEL_AGREEMENT,
                              "graphs": "fp32" if cfg.precision != "fp32" else "these"}
        if reduced:
            manifest["precision_check"] = reduced
        manifest["structure"] = structure
        manifest["export"] = {"seconds": round(time.perf_counter() - start, 1), "opset": cfg.opset,
                              "simplify": cfg.simplify, "checkpoint": str(cfg.checkpoint),
                              "checkpoint_step": state.get("step"), "data": cfg.data,
                              "torch": torch.__version__, "onnx": onnx.__version__,
                              "onnxruntime": onnxruntime.__version__}
        parse_manifest(manifest)  # what the runtime will read must parse
        (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1) + "\n")
        if reduced:  # the fp32 graphs were already loaded and checked by the parity engine
            Engine(tmp, EngineOptions(warmup=False))  # loads, sha256 and I/O match the manifest
        for name in GRAPH_NAMES:
            (tmp / f"{name}.onnx").replace(out / f"{name}.onnx")
        for provider, names in REFERENCE_FOR.items():  # an earlier export's variants go, or are replaced
            for name in names:
                file = _variant_file(name, provider)
                if (tmp / file).is_file():
                    (tmp / file).replace(out / file)
                else:
                    (out / file).unlink(missing_ok=True)
        (tmp / MANIFEST_FILE).replace(out / MANIFEST_FILE)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _dataset(root: str, split: str, fit: ModelInput):
    """The split's frames fitted to the model (any source open_dataset reads); ValueError when it has none."""
    try:
        ds = open_dataset(root, split=split, fit=fit)
    except DatasetError as e:
        raise ValueError(str(e)) from None
    if not ds.keys:
        raise ValueError(f"{root} has no {split} frames")
    return ds


def _export_graph(model: MCOP, name: str, io: tuple, path: Path, opset: int) -> None:
    inputs, outputs = io
    rng = torch.Generator().manual_seed(0)
    args = tuple(torch.randint(0, 256, t.shape, dtype=torch.uint8, generator=rng) if t.dtype == "uint8"
                 else torch.rand(t.shape, generator=rng) + 1.0 for t in inputs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer notes on constants (grid sizes): the shapes are fixed by design
        torch.onnx.export(GRAPH_MODULES[name](model).eval(), args, str(path), input_names=[t.name for t in inputs],
                          output_names=[t.name for t in outputs], opset_version=opset, dynamo=False,
                          do_constant_folding=True)


def _simplify(path: Path) -> None:
    import onnxslim

    onnx.save(onnxslim.slim(onnx.load(str(path))), str(path))


def _metadata(model: MCOP, cfg: ExportConfig, val) -> dict:
    c = model.cfg
    q = c.query_grid
    names = list(val.camera_names) if val is not None else []  # every reader has them, fitted or not
    if len(names) != c.num_cameras:
        names = [f"cam{i}" for i in range(c.num_cameras)]
    return {
        "format": MANIFEST_FORMAT, "mcop_edge_version": mcop_edge.__version__, "preset": c.preset,
        "model_fingerprint": model_fingerprint(model),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "grid": {"shape": list(c.output_grid.shape), "voxel_size": list(c.output_grid.voxel_size),
                 "lower": [float(v) for v in c.output_grid.lower], "layout": "[X, Y, Z]"},
        "bev": {"shape": list(model.bev_geometry.shape), "cell": list(model.bev_geometry.cell),
                "channels": model.aar.out_channels, "compress": c.compress, "layout": "[C, Y, X]",
                "query_grid": {"shape": list(q.shape), "voxel_size": list(q.voxel_size)}},
        "classes": [{"id": i, "name": n, "rgb": list(rgb)} for i, (n, rgb) in enumerate(zip(CLASS_NAMES,
                                                                                             CLASS_COLORS_RGB))],
        "cameras": {"names": names, "image_size": list(c.image_size), "images": "uint8 RGB [N, H, W, 3]",
                    "ego_to_pixel": "float32 [N, 4, 4] = pad(K) · cam_from_ego (OpenCV optical frame)"},
        "normalisation": {"mean": list(c.image_mean), "std": list(c.image_std), "scale": 255.0,
                          "inside_graph": True},
        "quality": dataclasses.asdict(c.dmpg),
    }


def _variant_file(name: str, provider: str) -> str:
    """fusion.openvino.onnx for OpenVINOExecutionProvider's fusion graph."""
    return f"{name}.{provider.removesuffix('ExecutionProvider').lower()}.onnx"


def _manifest(meta: dict, io: dict, folder: Path, precision: str, variants: dict | None = None) -> dict:
    """The manifest for the graphs now in `folder` (and the providers' `variants`): sizes, sha256,
    I/O; metadata_props written into each."""
    graphs = {name: _graph_entry(meta, io, folder / f"{name}.onnx", name, precision) for name in GRAPH_NAMES}
    provider_graphs = {provider: {name: _graph_entry(meta, io, folder / _variant_file(name, provider), name,
                                                     precision) for name in names}
                       for provider, names in (variants or {}).items()}
    out = {**meta, "precision": precision, "graphs": graphs}
    if provider_graphs:
        out["provider_graphs"] = provider_graphs
    return out


def _graph_entry(meta: dict, io: dict, path: Path, name: str, precision: str) -> dict:
    """Stamp metadata_props into the graph at `path`; its manifest entry (file, sha256, bytes, I/O)."""
    m = onnx.load(str(path))
    props = {"mcop_edge.graph": name, "mcop_edge.precision": precision,
             **{f"mcop_edge.{k}": v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}}
    del m.metadata_props[:]
    for k, v in props.items():
        m.metadata_props.add(key=k, value=v)
    m.producer_name, m.producer_version = "mcop-edge", mcop_edge.__version__
    onnx.save(m, str(path))  # self-contained: these graphs are far below protobuf's 2 GB
    data = path.read_bytes()
    inputs, outputs = io[name]
    return {"file": path.name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
            "inputs": [t.to_dict() for t in inputs], "outputs": [t.to_dict() for t in outputs]}


def _parity(model: MCOP, engine: Engine, val, cfg: ExportConfig) -> dict:
    rng = np.random.default_rng(cfg.seed)
    W, H = model.cfg.image_size
    N = model.cfg.num_cameras
    stages = {"random": verify.stage_parity(model, engine, rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
                                            verify.synthetic_rig(model), 55.0, rng),
              "random, cameras seeing no query": verify.stage_parity(
                  model, engine, rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8), verify.sky_rig(model), 55.0, rng)}
    chains = {}
    if val is not None:
        for scene, frame in val.keys[: cfg.parity_frames]:
            f = val.load(scene, frame)
            for k in range(f.num_uavs):
                stages[f"{scene}/{frame}/uav{k}"] = verify.stage_parity(
                    model, engine, f.images[k], f.ego_to_pixel[k].astype(np.float32), float(f.altitude[k]), rng)
            chains[f"{scene}/{frame}"] = verify.chain_parity(model, engine, f)
    report = {"stage": stages, "worst_stage": verify.worst(list(stages.values()))}
    if chains:
        report |= {"chain": chains, "worst_chain": verify.worst(list(chains.values()))}
    return report


# ---- command line -----------------------------------------------------------------------------
def config_from_args(a: argparse.Namespace) -> ExportConfig:
    return ExportConfig(checkpoint=a.checkpoint, out=a.out, data=a.data, opset=a.opset, simplify=a.simplify,
                        precision="int8" if a.int8 else "fp16" if a.fp16 else "fp32",
                        parity_frames=a.parity_frames, calibration_frames=a.calibration_frames,
                        eval_frames=a.eval_frames)


def summary(manifest: dict, out: str) -> str:
    lines = [f"{'graph':<8} {'bytes':>10}  sha256", *(f"{n:<8} {g['bytes']:>10,}  {g['sha256'][:16]}"
                                                      for n, g in manifest["graphs"].items())]
    ws, wc = manifest["parity"]["worst_stage"], manifest["parity"].get("worst_chain")
    lines.append(f"parity (worst of {len(manifest['parity']['stage'])} inputs): bev_feat rel err "
                 f"{ws['bev_feat_rel_err']:.1e}, fusion logits rel err {ws['logits_rel_err']:.1e}, "
                 f"labels identical {100 * ws['label_agreement']:.3f} %, quality abs err {ws['quality_abs_err']:.1e}, "
                 f"support identical {100 * ws['support_agreement']:.3f} %")
    if wc:
        lines.append(f"chain vs torch forward (worst of {len(manifest['parity']['chain'])} swarm frames): labels "
                     f"identical alone {100 * wc['alone_label_agreement']:.3f} %, with peers "
                     f"{100 * wc['collaborative_label_agreement']:.3f} %, transmitted cells "
                     f"{100 * wc['cells_agreement']:.3f} % (fewest {wc['cells_sent']:,} cells in a frame), logits rel "
                     f"err with peers {wc['collaborative_logits_rel_err']:.1e}")
    for provider, p in manifest["parity"].get("provider_graphs", {}).items():
        files = ", ".join(g["file"] for g in manifest["provider_graphs"][provider].values())
        w = p["worst_stage"]
        lines.append(f"{provider}: {files} (reference form), fusion logits rel err {w['logits_rel_err']:.1e}, "
                     f"labels identical {100 * w['label_agreement']:.3f} %")
    pc = manifest.get("precision_check")
    if pc and not pc.get("runs_on_cpu", True):
        lines.append(f"{manifest['precision']}: not checked, onnxruntime's CPU provider cannot run these graphs "
                     f"({pc.get('detail', '')[:200]})")
    elif pc:
        lines.append(f"{manifest['precision']}: mIoU alone {pc['miou_alone_fp32']:.2f} → {pc['miou_alone']:.2f}, "
                     f"with peers {pc['miou_collab_fp32']:.2f} → {pc['miou_collab']:.2f} ({pc['frames']} val frames)")
    lines.append(f"export took {manifest['export']['seconds']} s; wrote {out}")
    lines.append(f"serve it: mcop-edge serve --models {out} --uav-id 1 --port 8101")
    return "\n".join(lines)


def run(a: argparse.Namespace, prog: str) -> int:
    """Export with parsed options; errors are printed as `PROG: error: ...` (exit 2 for bad input, 1
    when the graphs fail their checks)."""
    try:
        manifest = export(config_from_args(a))
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(manifest, indent=1) + "\n")
    except verify.ExportError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    except (ValueError, CheckpointError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    print(summary(manifest, a.out))
    return 0


def main(argv: list[str] | None = None, prog: str = "to_onnx.py") -> int:
    """The command line of `python export/to_onnx.py` (and `mcop-edge export`, as `prog`)."""
    p = add_arguments(argparse.ArgumentParser(prog=prog, description=DESCRIPTION))
    return run(p.parse_args(argv), p.prog)


if __name__ == "__main__":
    sys.exit(main())
