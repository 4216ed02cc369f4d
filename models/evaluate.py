"""`mcop-edge eval`: single-UAV and collaborative occupancy figures of a checkpoint on the same
frames, and the communication volume per transmission."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.miou import OccupancyMetrics

from .checkpoint import load_model
from .coverage import PillarCoverage, pillar_classes
from .data.source import ModelInput, open_dataset
from .network.mcop import MCOP, labels_xyz


@dataclass(frozen=True)
class EvalConfig:
    data: str
    checkpoint: str
    split: str = "val"
    uavs: int | None = None  # use the first N UAVs of each frame (default: all)
    threshold: float | None = None  # DMPG ξ override (default: the checkpoint's)
    select: str | None = None  # "dmpg" or "full" (every cell of the peers' grids); default: the checkpoint's
    max_frames: int | None = None


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    model, state = load_model(cfg.checkpoint)
    if cfg.threshold is not None or cfg.select is not None:
        model = with_dmpg(model, cfg.threshold, cfg.select)
    ds = open_dataset(cfg.data, split=cfg.split, fit=ModelInput.of(model.cfg))
    keys = ds.keys[: cfg.max_frames] if cfg.max_frames else ds.keys
    if not keys:
        raise ValueError(f"{cfg.data} has no {cfg.split} frames")
    single_cam, single_swarm, collab = OccupancyMetrics(), OccupancyMetrics(), OccupancyMetrics()
    coverage = PillarCoverage()
    sizes: list[int] = []
    full_sizes: list[int] = []
    from tqdm import tqdm

    start = time.perf_counter()
    with torch.no_grad():
        for scene, frame in tqdm(keys, desc="eval", unit="frame", disable=not progress):
            f = ds.load(scene, frame)
            K = f.num_uavs if cfg.uavs is None else min(cfg.uavs, f.num_uavs)
            args = (torch.from_numpy(f.images[:K])[None], torch.from_numpy(f.ego_to_pixel[:K]).float()[None],
                    torch.from_numpy(f.world_from_ego[:K]).float()[None],
                    torch.from_numpy(f.altitude[:K].astype(np.float32))[None])
            alone = labels_xyz(model(*args, collaborate=False)["logits"])[0].numpy()
            out = model(*args, collaborate=True)
            together = labels_xyz(out["logits"])[0].numpy()
            cells = out["transmitted_cells"][0].numpy()  # [K·(K-1), Y', X'], ego-major
            for k in range(K):
                single_cam.update(alone[k], f.semantics[k], f.mask_camera[k])
                single_swarm.update(alone[k], f.semantics[k], f.mask_swarm[k])
                collab.update(together[k], f.semantics[k], f.mask_swarm[k])
                received = cells[k * (K - 1):(k + 1) * (K - 1)].any(0)
                coverage.update(pillar_classes(f.semantics[k], model.cfg.query_downsample),
                                out["support"][0, k].numpy(), received)
            C = out["transmitted"].shape[2] if out["transmitted"].numel() else model.aar.out_channels
            grid_cells = int(np.prod(model.bev_geometry.shape))
            for pair in cells:  # one per (ego, peer) pair
                sizes.append(blob_bytes(int(pair.sum()), C, grid_cells))
                full_sizes.append(blob_bytes(grid_cells, C, grid_cells))
    sizes_arr = np.array(sizes or [0])
    return {
        "checkpoint": cfg.checkpoint, "split": cfg.split, "frames": len(keys), "uavs": cfg.uavs,
        "dmpg_threshold": model.cfg.dmpg.threshold, "dmpg_mode": model.cfg.dmpg.mode, "compress": model.cfg.compress,
        "single_in_mask_camera": single_cam.summary(), "single_in_mask_swarm": single_swarm.summary(),
        "collaborative_in_mask_swarm": collab.summary(), "pillar_coverage": coverage.summary(),
        "cv_bytes": {"mean": float(sizes_arr.mean()), "p95": float(np.percentile(sizes_arr, 95)),
                     "mean_MB": float(sizes_arr.mean() / 1e6), "mean_KiB": float(sizes_arr.mean() / 1024),
                     "full_grid_bytes": int(full_sizes[0]) if full_sizes else 0, "transmissions": len(sizes)},
        "seconds": round(time.perf_counter() - start, 1),
    }


def with_dmpg(model: MCOP, threshold: float | None, mode: str | None) -> MCOP:
    """The same weights with another DMPG ξ and/or mode (both are pure inference settings)."""
    from .network.dmpg import DMPG

    dmpg = model.cfg.dmpg
    dmpg = replace(dmpg, threshold=dmpg.threshold if threshold is None else threshold, mode=mode or dmpg.mode)
    cfg = replace(model.cfg, dmpg=dmpg)
    old = model.dmpg
    model.cfg = cfg
    model.dmpg = DMPG(model.aar.out_channels, model.bev_geometry, cfg.dmpg)
    model.dmpg.load_state_dict(old.state_dict())
    return model.eval()
