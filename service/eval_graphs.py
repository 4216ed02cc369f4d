"""`mcop-edge eval --models DIR`: the exported graphs on a benchmark split under onnxruntime (no
torch): single-UAV and collaborative mIoU through the same in-process chain the export verifies
(`runtime.pipeline.predict_swarm`). Every source (the benchmark, nuScenes format, COLMAP) is read
by the dataset readers of models/data, which need no torch, imported here only when needed and
fitted to the graphs' image size and grid (docs/DATASET.md)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.miou import SceneMetrics, per_scene_json
from mcop_edge.runtime.pipeline import predict_swarm

from .profile_input import InputError


def _dataset_frames(root: Path, split: str, max_frames: int | None, engine: Engine):
    """(keys, load) of any dataset the readers know, its frames fitted to the graphs (resized to cover
    and centre-cropped with their projection, as the daemon fits an upload; labels resampled to the
    graphs' grid); InputError for a bad dataset or an empty split."""
    from mcop_edge.models.data.reader import DatasetError
    from mcop_edge.models.data.source import ModelInput, open_dataset

    m = engine.manifest
    try:
        ds = open_dataset(root, split=split, fit=ModelInput(tuple(m.image_size), m.grid))
    except DatasetError as e:
        raise InputError(str(e)) from None
    if not ds.keys:
        raise InputError(f"{root} has no {split} frames")

    def load(scene: str, frame: int) -> dict:
        try:
            f = ds.load(scene, frame)
        except DatasetError as e:
            raise InputError(str(e)) from None
        return {"images": f.images, "e2p": f.ego_to_pixel.astype(np.float32), "world_from_ego": f.world_from_ego,
                "altitude": f.altitude, "semantics": f.semantics, "mask_camera": f.mask_camera,
                "mask_swarm": f.mask_swarm}

    return (ds.keys[:max_frames] if max_frames else list(ds.keys)), load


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
    keys, load = _dataset_frames(Path(data), split, max_frames, engine)
    alone_cam, alone_swarm, collab = SceneMetrics(), SceneMetrics(), SceneMetrics()
    bytes_sent: list[int] = []
    start = time.perf_counter()
    for scene, frame in tqdm(keys, desc="eval", unit="frame", disable=not progress):
        f = load(scene, frame)
        uavs = len(f["images"])
        args = (engine, f["images"], f["e2p"], f["world_from_ego"], f["altitude"])
        alone = predict_swarm(*args, collaborate=False, outputs=("labels",))
        lost = rng.random((uavs, uavs)) < drop
        together = predict_swarm(*args, collaborate=True, outputs=("labels",), value_dtype=value_dtype,
                                 byte_budget=byte_budget, lost=lost)
        bytes_sent += [int(b) for got in together for b in got["blob_bytes"]]
        for k in range(uavs):
            alone_cam.update(scene, alone[k]["labels"], f["semantics"][k], f["mask_camera"][k])
            alone_swarm.update(scene, alone[k]["labels"], f["semantics"][k], f["mask_swarm"][k])
            collab.update(scene, together[k]["labels"], f["semantics"][k], f["mask_swarm"][k])
    return {"models": models, "split": split, "frames": len(keys), "providers": engine.providers,
            "openvino_precision": openvino_precision if "OpenVINOExecutionProvider" in engine.providers else None,
            "single_in_mask_camera": alone_cam.pooled().summary(),
            "single_in_mask_swarm": alone_swarm.pooled().summary(),
            "collaborative_in_mask_swarm": collab.pooled().summary(),
            # each scene's confusion matrices of the three figures (for `mcop-edge compare`)
            "per_scene": per_scene_json({"single_in_mask_camera": alone_cam.confusions(),
                                         "single_in_mask_swarm": alone_swarm.confusions(),
                                         "collaborative_in_mask_swarm": collab.confusions()}),
            "link": {"value_dtype": value_dtype, "byte_budget": byte_budget, "drop": drop, "seed": seed},
            "blob_bytes": {"mean": float(np.mean(bytes_sent)) if bytes_sent else 0.0,
                           "max": int(max(bytes_sent, default=0)), "received": len(bytes_sent)},
            "seconds": round(time.perf_counter() - start, 1)}
