"""`mcop-edge eval`: single-UAV and collaborative occupancy figures of a checkpoint on the same
frames, and the communication volume per transmission."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.miou import SceneMetrics, per_scene_json

from .checkpoint import load_model
from .coverage import PillarCoverage, pillar_classes
from .data.image_targets import camera_first_hits
from .data.source import ModelInput, open_dataset
from .error_structure import ErrorStructure, camera_centres
from .network.backbone import FIRST_LEVEL_STRIDE
from .network.mcop import MCOP, labels_xyz
from .swarm_regions import RegionMetrics, pillar_delivery, voxel_regions


@dataclass(frozen=True)
class EvalConfig:
    data: str
    checkpoint: str
    split: str = "val"
    uavs: int | None = None  # use the first N UAVs of each frame (default: all)
    every_ego: bool = False  # score every UAV, each in a swarm of itself and the next uavs − 1 (Setting)
    threshold: float | None = None  # DMPG ξ override (default: the checkpoint's)
    select: str | None = None  # "dmpg" or "full" (every cell of the peers' grids); default: the checkpoint's
    max_frames: int | None = None
    errors: bool = False  # where the errors lie, alone and with peers (error_structure.py)
    depth_oracle: bool = False  # the labels' first-hit depth gates the attention, for a model trained so (train.py)


ERROR_MASKS = ("in_mask_camera", "in_mask_swarm")


@dataclass(frozen=True)
class Setting:
    """One way of running the swarm on frames encoded once: `evaluate_settings` scores several."""

    name: str
    collaborate: bool = True
    uavs: int | None = None  # the first N UAVs of each frame are the swarm (default: all)
    every_ego: bool = False  # with uavs: score every UAV, each in a swarm of itself and the next uavs − 1
    threshold: float | None = None  # DMPG ξ (default: the model's)
    mode: str | None = None  # "dmpg" or "full" (default: the model's)
    budget: int | None = None  # bytes per transmission, fp16; the best-quality cells that fit (wire.py)
    errors: tuple[str, ...] = ()  # the masks to find where the errors lie in: "in_mask_camera", "in_mask_swarm"
    regions: bool = False  # mask_swarm's metrics per region of swarm_regions.py (what the peers deliver)

    def __post_init__(self):  # a list read back from JSON, or the bool of an older cache, reads as a tuple
        object.__setattr__(self, "errors", tuple(self.errors or ()))
        if unknown := set(self.errors) - set(ERROR_MASKS):
            raise ValueError(f"Setting.errors: unknown masks {sorted(unknown)}; known: {', '.join(ERROR_MASKS)}")


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    model, _ = load_model(cfg.checkpoint)
    if cfg.depth_oracle and not model.cfg.depth_gate:
        raise ValueError(f"--depth-oracle gates the depth-aware attention: {cfg.checkpoint} has none "
                         "(trained without --depth-bins, or with --depth-attention off)")
    ds = open_dataset(cfg.data, split=cfg.split, fit=ModelInput.of(model.cfg))
    keys = ds.keys[: cfg.max_frames] if cfg.max_frames else ds.keys
    if not keys:
        raise ValueError(f"{cfg.data} has no {cfg.split} frames")
    settings = [Setting("alone", collaborate=False, uavs=cfg.uavs, every_ego=cfg.every_ego,
                        errors=ERROR_MASKS if cfg.errors else (), regions=cfg.errors),
                Setting("together", uavs=cfg.uavs, every_ego=cfg.every_ego, threshold=cfg.threshold,
                        mode=cfg.select, errors=("in_mask_swarm",) if cfg.errors else (), regions=cfg.errors)]
    start = time.perf_counter()
    res = evaluate_settings(model, ds, keys, settings, progress, cfg.depth_oracle)
    alone, together = res["alone"], res["together"]
    return {
        "checkpoint": cfg.checkpoint, "split": cfg.split, "frames": len(keys), "uavs": cfg.uavs,
        "every_ego": cfg.every_ego, "depth_oracle": cfg.depth_oracle,
        "dmpg_threshold": together["dmpg_threshold"], "dmpg_mode": together["dmpg_mode"],
        "compress": model.cfg.compress, "single_in_mask_camera": alone["in_mask_camera"],
        "single_in_mask_swarm": alone["in_mask_swarm"], "collaborative_in_mask_swarm": together["in_mask_swarm"],
        "pillar_coverage": together["pillar_coverage"], "cv_bytes": together["cv_bytes"],
        # each scene's confusion matrices of the three figures above (rows true, columns predicted)
        "per_scene": per_scene_json({"single_in_mask_camera": alone["per_scene"]["in_mask_camera"],
                                     "single_in_mask_swarm": alone["per_scene"]["in_mask_swarm"],
                                     "collaborative_in_mask_swarm": together["per_scene"]["in_mask_swarm"]}),
        **({"errors_alone_in_mask_camera": alone["errors"]["in_mask_camera"],
            "errors_alone_in_mask_swarm": alone["errors"]["in_mask_swarm"],
            "errors_collaborative_in_mask_swarm": together["errors"]["in_mask_swarm"],
            "regions_alone_in_mask_swarm": alone["regions"],
            "regions_collaborative_in_mask_swarm": together["regions"]} if cfg.errors else {}),
        "seconds": round(time.perf_counter() - start, 1),
    }


def evaluate_settings(model: MCOP, ds, keys: list, settings: list[Setting], progress: bool = True,
                      depth_oracle: bool = False) -> dict[str, dict]:
    """Every setting on the same frames of `ds` (fitted to the model), each frame's UAVs encoded once:
    per setting, the occupancy metrics inside mask_camera and mask_swarm (and each scene's confusion
    matrices in both, which `mcop-edge compare` resamples: scene_bootstrap.py), the pillar coverage and
    the bytes of every transmission (and, where the setting asks, where the errors lie, and the
    metrics per region of what the peers deliver: swarm_regions.py, by what the first collaborating
    setting transmitted, so that every setting is scored in the same regions). With `depth_oracle`,
    the labels' first-hit depth gates the attention (`encode_frame`)."""
    from tqdm import tqdm

    from .network.wire import WireConfig

    dmpgs = {s.name: dmpg_variant(model, s.threshold, s.mode) for s in settings}
    metrics = {s.name: (SceneMetrics(), SceneMetrics(), PillarCoverage(), []) for s in settings}
    depth = model.cfg.output_grid.shape[2]
    errors = {s.name: {m: ErrorStructure(depth) for m in s.errors} for s in settings}
    regions = {s.name: RegionMetrics() for s in settings if s.regions}
    # the first collaborating setting runs first on each frame: its transmissions set everyone's regions
    order = sorted(settings, key=lambda s: not s.collaborate)
    if regions:
        _check_regions_source(order[0], [s for s in settings if s.regions])
    C, grid_cells = model.aar.out_channels, int(np.prod(model.bev_geometry.shape))
    model.eval()
    with torch.no_grad():
        for scene, frame in tqdm(keys, desc="eval", unit="frame", disable=not progress):
            f = ds.load(scene, frame)
            enc, world, altitude = encode_frame(model, f, depth_oracle)
            delivery = {}  # per swarm (its UAVs): the ego's (requested, delivered) pillars [K, Y', X']
            for s in order:
                wire = None if s.budget is None else WireConfig(0.0, 0.0, 0.0, budget=s.budget)
                cam, swarm, coverage, sizes = metrics[s.name]
                for uavs, scored in swarms_of(s, f.num_uavs):
                    K = len(uavs)
                    out = model.exchange({k: v[:, uavs] for k, v in enc.items()}, world[:, uavs], altitude[:, uavs],
                                         s.collaborate, wire, dmpgs[s.name])
                    labels = labels_xyz(out["logits"])[0].numpy()
                    if regions and s is order[0]:
                        delivery[tuple(uavs)] = pillar_delivery(out, K)
                    cells = out["transmitted_cells"][0].numpy()  # [K·(K-1), Y', X'], ego-major
                    for k in scored:
                        u = uavs[k]
                        cam.update(scene, labels[k], f.semantics[u], f.mask_camera[u])
                        if "in_mask_camera" in s.errors:  # rays from its own cameras
                            errors[s.name]["in_mask_camera"].update(
                                labels[k], f.semantics[u], f.mask_camera[u],
                                camera_centres(f.cam_from_ego, f.world_from_ego, u, [u]), f.grid)
                        if "in_mask_swarm" in s.errors:  # rays from every camera of the swarm
                            errors[s.name]["in_mask_swarm"].update(
                                labels[k], f.semantics[u], f.mask_swarm[u],
                                camera_centres(f.cam_from_ego, f.world_from_ego, u, uavs), f.grid)
                        swarm.update(scene, labels[k], f.semantics[u], f.mask_swarm[u])
                        if s.regions:
                            requested, delivered = delivery[tuple(uavs)]
                            where = voxel_regions(f.mask_camera[u], f.mask_swarm[u], requested[k], delivered[k],
                                                  model.cfg.query_downsample)
                            regions[s.name].update(labels[k], f.semantics[u], where)
                        received = cells[k * (K - 1):(k + 1) * (K - 1)]  # [K-1, Y', X'] what its peers sent it
                        coverage.update(pillar_classes(f.semantics[u], model.cfg.query_downsample),
                                        out["support"][0, k].numpy(),
                                        received.any(0) if s.collaborate and K > 1 else
                                        np.zeros(model.bev_geometry.shape, bool))
                        sizes += [blob_bytes(int(pair.sum()), C, grid_cells) for pair in received]  # one per peer
    results = {}
    for s in settings:
        cam, swarm, coverage, sizes = metrics[s.name]
        arr = np.array(sizes or [0])
        results[s.name] = {
            "setting": dataclasses.asdict(s), "dmpg_threshold": dmpgs[s.name].cfg.threshold,
            "dmpg_mode": dmpgs[s.name].cfg.mode, "in_mask_camera": cam.pooled().summary(),
            "in_mask_swarm": swarm.pooled().summary(),
            "pillar_coverage": coverage.summary(),
            "per_scene": {"in_mask_camera": cam.confusions(), "in_mask_swarm": swarm.confusions()},  # {scene: [C, C]}
            "cv_bytes": {"mean": float(arr.mean()), "p95": float(np.percentile(arr, 95)),
                         "mean_MB": float(arr.mean() / 1e6), "mean_KiB": float(arr.mean() / 1024),
                         "full_grid_bytes": blob_bytes(grid_cells, C, grid_cells), "transmissions": len(sizes)}}
        if s.errors:
            results[s.name]["errors"] = {m: e.summary() for m, e in errors[s.name].items()}
        if s.regions:
            results[s.name]["regions"] = regions[s.name].summary()
    return results


def _check_regions_source(source: Setting, scored: list[Setting]) -> None:
    """The regions come from `source`'s transmissions: it must collaborate, and every setting scored in
    them must run the same swarms."""
    if not source.collaborate:
        raise ValueError("Setting.regions needs a collaborating setting, whose transmissions define the regions")
    if other := [s.name for s in scored if (s.uavs, s.every_ego) != (source.uavs, source.every_ego)]:
        raise ValueError(f"Setting.regions: {', '.join(other)} must run the swarms of {source.name!r} "
                         "(the same uavs and every_ego)")


def swarms_of(s: Setting, num_uavs: int) -> list[tuple[list[int], list[int]]]:
    """The swarms a setting runs on a frame of `num_uavs` UAVs: (the UAVs' indices, the positions in
    that list that are scored). By default one swarm, the first `uavs` UAVs, all scored; with
    `every_ego`, one swarm per UAV u, [u, u+1, …] cyclically, scoring u alone, so that settings with
    different `uavs` score the same egos inside the same masks."""
    K = num_uavs if s.uavs is None else min(s.uavs, num_uavs)
    if not s.every_ego:
        return [(list(range(K)), list(range(K)))]
    return [([(u + i) % num_uavs for i in range(K)], [0]) for u in range(num_uavs)]


def encode_frame(model: MCOP, f,
                 depth_oracle: bool = False) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """One swarm frame's UAVs encoded once, as `MCOP.exchange` takes them: the encoder outputs
    [1, K, ...], world_from_ego [1, K, 4, 4] and altitude [1, K]. With `depth_oracle`, each camera's
    first-hit depth on the stride-8 cells, from the frame's labels, gates the attention."""
    known = None
    if depth_oracle:
        H, W = f.images.shape[2:4]
        known = torch.from_numpy(camera_first_hits(f.semantics, f.grid, f.ego_to_pixel, (W, H), FIRST_LEVEL_STRIDE,
                                                   model.cfg.depth_max)[0])  # [K, N, h0, w0]
    enc = model.encode(torch.from_numpy(f.images), torch.from_numpy(f.ego_to_pixel).float(), known)
    return ({k: v[None] for k, v in enc.items()}, torch.from_numpy(f.world_from_ego).float()[None],
            torch.from_numpy(f.altitude.astype(np.float32))[None])


def dmpg_variant(model: MCOP, threshold: float | None, mode: str | None):
    """The model's DMPG with another ξ and/or mode on the same weights (both are inference settings)."""
    from .network.dmpg import DMPG

    dmpg = model.cfg.dmpg
    dmpg = replace(dmpg, threshold=dmpg.threshold if threshold is None else threshold, mode=mode or dmpg.mode)
    if dmpg == model.cfg.dmpg:
        return model.dmpg
    variant = DMPG(model.aar.out_channels, model.bev_geometry, dmpg).to(next(model.parameters()).device)
    variant.load_state_dict(model.dmpg.state_dict())
    return variant.eval()
