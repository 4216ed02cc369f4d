"""`mcop-edge eval --models DIR`: the exported graphs on a benchmark split under onnxruntime (no
torch): single-UAV and collaborative mIoU through the same in-process chain the export verifies
(`runtime.pipeline.predict_swarm`). It reads the synthetic benchmark's files directly, as the demo
does; any other source (nuScenes format, COLMAP) through the training side's readers, imported here
only when needed and fitted to the graphs' image size and grid (docs/DATASET.md)."""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.geometry import ego_to_pixel
from mcop_edge.runtime.images import fit_to_model
from mcop_edge.runtime.miou import OccupancyMetrics
from mcop_edge.runtime.pipeline import predict_swarm

from .profile_input import InputError, read_index


def _frames(root: Path, split: str, max_frames: int | None) -> list[tuple[str, int, int]]:
    index = read_index(root)
    keys = [(s["name"], f, s["uavs"]) for s in index["scenes"] if s["split"] == split for f in range(s["frames"])]
    if not keys:
        raise InputError(f"{root} has no {split} frames")
    return keys[:max_frames] if max_frames else keys


def _load(root: Path, scene: str, frame: int, uavs: int, size: tuple[int, int] | None = None) -> dict:
    """One swarm frame of the benchmark's files; with `size` (W, H), every image of another size is
    fitted to it (resized to cover, centre-cropped) with its projection, as the daemon fits an upload."""
    out: dict[str, list] = {k: [] for k in ("images", "e2p", "world_from_ego", "altitude", "semantics", "mask_camera",
                                            "mask_swarm")}
    for k in range(uavs):
        udir = root / "scenes" / scene / f"frame_{frame:03d}" / f"uav_{k}"
        meta = json.loads((udir / "meta.json").read_text())
        imgs, e2ps = [], []
        for c in meta["cameras"]:
            img = cv2.imread(str(udir / c["image"]), cv2.IMREAD_COLOR)
            if img is None:
                raise InputError(f"cannot read {udir / c['image']}")
            img, e2p = cv2.cvtColor(img, cv2.COLOR_BGR2RGB), np.array(c["ego_to_pixel"])
            if size is not None and img.shape[1::-1] != tuple(size):
                img, K = fit_to_model(img, np.array(c["intrinsics"]), size)
                e2p = ego_to_pixel(K, np.array(c["cam_from_ego"]))
            imgs.append(img)
            e2ps.append(e2p)
        out["images"].append(np.stack(imgs))
        out["e2p"].append(np.array(e2ps, dtype=np.float32))
        out["world_from_ego"].append(np.array(meta["world_from_ego"]))
        out["altitude"].append(float(meta["altitude"]))
        with np.load(udir / "labels.npz") as z:
            for key in ("semantics", "mask_camera", "mask_swarm"):
                out[key].append(z[key])
    return {k: np.stack(v) for k, v in out.items()}


def _real_frames(root: Path, split: str, max_frames: int | None, engine: Engine):
    """(keys, load) of a real dataset, its frames fitted to the graphs; InputError for a bad dataset."""
    from mcop_edge.models.data.reader import DatasetError
    from mcop_edge.models.data.source import ModelInput, open_dataset

    m = engine.manifest
    try:
        ds = open_dataset(root, split=split, fit=ModelInput(tuple(m.image_size), m.grid))
    except DatasetError as e:
        raise InputError(str(e)) from None
    if not ds.keys:
        raise InputError(f"{root} has no {split} frames")
    keys = [(scene, frame, len(ds.uav_names)) for scene, frame in ds.keys]

    def load(_root: Path, scene: str, frame: int, _uavs: int) -> dict:
        try:
            f = ds.load(scene, frame)
        except DatasetError as e:
            raise InputError(str(e)) from None
        return {"images": f.images, "e2p": f.ego_to_pixel.astype(np.float32), "world_from_ego": f.world_from_ego,
                "altitude": f.altitude, "semantics": f.semantics, "mask_camera": f.mask_camera,
                "mask_swarm": f.mask_swarm}

    return (keys[:max_frames] if max_frames else keys), load


def evaluate_graphs(models: str, data: str, split: str = "val", max_frames: int | None = None,
                    providers: tuple[str, ...] = ("cpu",), openvino_precision: str = "f32",
                    progress: bool = True, value_dtype: str = "fp16", byte_budget: int | None = None,
                    drop: float = 0.0, seed: int = 0) -> dict:
    """The link as the daemons run it: blobs of `value_dtype`, at most `byte_budget` bytes each, and
    each answer lost with probability `drop` (drawn per ego–peer pair from `seed`)."""
    from tqdm import tqdm

    if not 0.0 <= drop <= 1.0:
        raise ValueError(f"drop must be a share in [0, 1], got {drop}")
    rng = np.random.default_rng(seed)

    engine = Engine(models, EngineOptions(providers=providers, openvino_precision=openvino_precision))
    root = Path(data)
    if (root / "index.json").is_file():
        keys = _frames(root, split, max_frames)
        load = functools.partial(_load, size=tuple(engine.manifest.image_size))
    else:
        keys, load = _real_frames(root, split, max_frames, engine)
    alone_cam, alone_swarm, collab = OccupancyMetrics(), OccupancyMetrics(), OccupancyMetrics()
    bytes_sent: list[int] = []
    start = time.perf_counter()
    for scene, frame, uavs in tqdm(keys, desc="eval", unit="frame", disable=not progress):
        f = load(root, scene, frame, uavs)
        args = (engine, f["images"], f["e2p"], f["world_from_ego"], f["altitude"])
        alone = predict_swarm(*args, collaborate=False, outputs=("labels",))
        lost = rng.random((uavs, uavs)) < drop
        together = predict_swarm(*args, collaborate=True, outputs=("labels",), value_dtype=value_dtype,
                                 byte_budget=byte_budget, lost=lost)
        bytes_sent += [int(b) for got in together for b in got["blob_bytes"]]
        for k in range(uavs):
            alone_cam.update(alone[k]["labels"], f["semantics"][k], f["mask_camera"][k])
            alone_swarm.update(alone[k]["labels"], f["semantics"][k], f["mask_swarm"][k])
            collab.update(together[k]["labels"], f["semantics"][k], f["mask_swarm"][k])
    return {"models": models, "split": split, "frames": len(keys), "providers": engine.providers,
            "openvino_precision": openvino_precision if "OpenVINOExecutionProvider" in engine.providers else None,
            "single_in_mask_camera": alone_cam.summary(), "single_in_mask_swarm": alone_swarm.summary(),
            "collaborative_in_mask_swarm": collab.summary(),
            "link": {"value_dtype": value_dtype, "byte_budget": byte_budget, "drop": drop, "seed": seed},
            "blob_bytes": {"mean": float(np.mean(bytes_sent)) if bytes_sent else 0.0,
                           "max": int(max(bytes_sent, default=0)), "received": len(bytes_sent)},
            "seconds": round(time.perf_counter() - start, 1)}
