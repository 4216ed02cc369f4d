"""`mcop-edge train`: AdamW with a cosine schedule on the synthetic benchmark, augmentation,
progress with loss and ETA, checkpoints with the config inside, resume, seeds; CUDA when present
and DistributedDataParallel under `torchrun`."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from mcop_edge.runtime import geometry as G

from .checkpoint import config_from_dict, read_checkpoint, save_checkpoint
from .data.augment import AugmentConfig, augment_camera
from .data.image_targets import camera_first_hits, mark_tall_vehicles
from .data.source import ModelInput, open_dataset, spread
from .network.backbone import FIRST_LEVEL_STRIDE
from .network.config import network_config
from .network.dmpg import DMPGConfig
from .network.losses import LossConfig, class_weights, height_weights, mcop_loss
from .network.mcop import MCOP
from .network.wire import WireConfig


@dataclass(frozen=True)
class TrainConfig:
    data: str  # benchmark folder (mcop-edge synth)
    out: str  # run folder: last.pt, model.pt, log.jsonl, train.json
    preset: str = "tiny"
    collab: bool = True  # train with peers (supervised in mask_swarm) or alone (mask_camera)
    compress: str = "aar"
    aar_straight_through: bool = True  # task-loss gradient through AAR's valid mask (docs/MODEL.md)
    threshold: float = 0.8  # DMPG ξ
    select: str = "dmpg"  # what peers send in training: "dmpg" (request ∩ support) or "full" (every cell)
    depth_bins: int = 0  # depth-aware Voxel-Image Attention with this many bins (network/depth.py); 0: off
    depth_attention: bool = True  # with depth_bins; False: the depth head is a training target only
    depth_oracle: bool = False  # with depth_bins: the labels' first-hit depth gates the attention (a diagnostic)
    depth_prior: bool = False  # with depth_bins: the depth head reads the ground plane's depth (network/depth.py)
    ground_gate: bool = False  # with the depth gate and image_classes: the gate takes the plane on ground pixels
    depth_space: str = "camera"  # with depth_bins: the bins' camera z, or "height" of the surface (network/config.py)
    image_classes: bool = False  # auxiliary image-plane class head (network/image_aux.py)
    tall_vehicles: bool = False  # with image_classes: one more image class, vehicles above 3.2 m (image_targets.py)
    ray_depth: bool = False  # the image attention reads its anchors' camera depth (network/depth.py, RayDepthMix)
    line_of_sight: bool = False  # each output voxel samples the image for the decoder (network/line_of_sight.py)
    decoder_refine: bool = False  # a residual 3-D convolution at the output's x-y resolution (network/cafi.py)
    query_downsample: tuple[int, int, int] | None = None  # output cells per voxel query (x, y, z); None: the preset's
    backbone_width: int | None = None  # the ResNet's base width; None: the preset's (tiny 16)
    first_stride: int | None = None  # the FPN's first stride, 4 or 8; None: the preset's (8)
    head_activation: str | None = None  # the occupancy head's: softplus, relu or silu; None: the preset's (softplus)
    image_size: tuple[int, int] | None = None  # the model's (W, H) per camera; None: the preset's (tiny 256 × 128)
    lovasz: float = 0.0  # weight of the Lovász-softmax term (losses.py); 0: off
    height_weights: bool = False  # the focal term weighs a class more at the levels where it is rare (losses.py)
    affinity: float = 0.0  # weight of the scene-class affinity terms (losses.py); 0: off
    depth_weight: float = LossConfig.depth_weight  # of the depth head's cross-entropy, with depth_bins
    image_class_weight: float = LossConfig.image_class_weight  # of the image class head's, with image_classes
    image_lovasz: float = 0.0  # with image_classes: weight of Lovász-softmax on the image class head (losses.py)
    amp: bool = False  # bfloat16 autocast in the forward (CPU with AMX, or CUDA); the losses stay float32
    wire: bool = True  # transmissions go through the wire's rounding, trimming and losses (network/wire.py)
    wire_int8_share: float = WireConfig.int8_share
    wire_trim_share: float = WireConfig.trim_share
    wire_drop_share: float = WireConfig.drop_share
    epochs: int = 6
    lr: float | None = None  # default: the preset's (tiny 1e-3, paper 2e-4)
    weight_decay: float = 1e-4
    batch_frames: int = 1  # swarm frames per step (each has K UAVs)
    seed: int = 0
    augment: bool = True
    max_steps: int | None = None  # stop early (smoke runs, or a run to --resume); the schedule spans the epochs
    loader_workers: int = 1
    save_every: int = 100  # steps between writes of last.pt inside an epoch (it is also written at each epoch's end)
    resume: bool = False
    init: str | None = None  # start from this checkpoint's weights (the same network), with a new schedule


# The paper trains with 2e-4 at 8 frames per step on GPUs; the tiny preset steps on one swarm frame
# and gets through ~1,600 steps in an hour on 2 cores, where 2e-4 had learned only "ground at the
# bottom, free above" after an epoch (docs/RESULTS.md).
DEFAULT_LR = {"tiny": 1e-3, "paper": 2e-4}


def supervised_counts(ds, collab: bool, frames: int = 100) -> np.ndarray:
    """Voxels per class and height level [7, Z] inside the supervision mask over up to `frames` frames
    spread over `ds` (labels [K, X, Y, Z])."""
    counts = None
    for scene, frame in spread(ds.keys, frames):
        f = ds.load(scene, frame, images=False)
        mask = f.mask_swarm if collab else f.mask_camera  # [K, X, Y, Z]
        levels = np.broadcast_to(np.arange(mask.shape[-1]), mask.shape)[mask]
        per = np.bincount(f.semantics[mask].astype(np.int64) * mask.shape[-1] + levels,
                          minlength=7 * mask.shape[-1]).reshape(7, mask.shape[-1])
        counts = per if counts is None else counts + per
    return counts


class SwarmTorchDataset(Dataset):
    """Frames of any dataset source, fitted to the model, as tensors; augmented per camera with the
    calibration kept consistent. With `depth_max`, also each camera's first-hit depth and class
    [K, N, h, w] on the stride-8 cells (image_targets.py), from the augmented calibration; with
    `tall_vehicles` too, the class marks the vehicles that reach above 3.2 m (`mark_tall_vehicles`)."""

    def __init__(self, root: str, split: str, augment: AugmentConfig | None, seed: int, fit: ModelInput,
                 depth_max: float | None = None, tall_vehicles: bool = False) -> None:
        if tall_vehicles and depth_max is None:
            raise ValueError("tall_vehicles marks the first hits' classes: pass depth_max with it")
        self.ds = open_dataset(root, split=split, fit=fit)
        if len(self.ds) == 0:
            raise ValueError(f"{root} has no {split} frames")
        self.augment, self.seed, self.epoch = augment, seed, 0
        self.depth_max, self.tall_vehicles = depth_max, tall_vehicles

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        f = self.ds[i]
        images, e2p = f.images.copy(), f.ego_to_pixel.astype(np.float64).copy()
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            for k in range(f.num_uavs):
                for c in range(f.num_cameras):
                    images[k, c], K = augment_camera(images[k, c], f.intrinsics[k, c], rng, self.augment)
                    e2p[k, c] = G.ego_to_pixel(K, f.cam_from_ego[k, c])
        item = {"images": torch.from_numpy(images), "ego_to_pixel": torch.from_numpy(e2p).float(),
                "world_from_ego": torch.from_numpy(f.world_from_ego).float(),
                "altitude": torch.from_numpy(f.altitude.astype(np.float32)),
                "semantics": torch.from_numpy(f.semantics), "mask_camera": torch.from_numpy(f.mask_camera),
                "mask_swarm": torch.from_numpy(f.mask_swarm)}
        if self.depth_max is not None:
            H, W = images.shape[2:4]
            depth, cls = camera_first_hits(f.semantics, f.grid, e2p, (W, H), FIRST_LEVEL_STRIDE, self.depth_max)
            if self.tall_vehicles:
                cls = np.stack([[mark_tall_vehicles(f.semantics[k], f.grid, e2p[k, c], depth[k, c], cls[k, c],
                                                    FIRST_LEVEL_STRIDE) for c in range(f.num_cameras)]
                                for k in range(f.num_uavs)])
            item["depth"] = torch.from_numpy(depth)  # [K, N, h, w], inf: none
            item["image_class"] = torch.from_numpy(cls)
        return item


def build_model(cfg: TrainConfig) -> MCOP:
    chosen = {"query_downsample": None if cfg.query_downsample is None else tuple(cfg.query_downsample),
              "backbone_width": cfg.backbone_width, "first_stride": cfg.first_stride,
              "head_activation": cfg.head_activation,
              "image_size": None if cfg.image_size is None else tuple(cfg.image_size)}
    overrides = {k: v for k, v in chosen.items() if v is not None}  # None: the preset's
    net = network_config(cfg.preset, compress=cfg.compress, dmpg=DMPGConfig(threshold=cfg.threshold, mode=cfg.select),
                         aar_straight_through=cfg.aar_straight_through, depth_bins=cfg.depth_bins,
                         depth_attention=cfg.depth_attention, depth_prior=cfg.depth_prior,
                         ground_gate=cfg.ground_gate, depth_space=cfg.depth_space, image_classes=cfg.image_classes,
                         tall_vehicles=cfg.tall_vehicles,
                         ray_depth=cfg.ray_depth, line_of_sight=cfg.line_of_sight,
                         decoder_refine=cfg.decoder_refine, **overrides)
    return MCOP(net)


# TrainConfig fields a resumed run must share with the run it continues (the schedule and batch order
# depend on them); max_steps may change, which is how a run is stopped early and continued.
RESUME_FIXED = ("collab", "lr", "weight_decay", "batch_frames", "seed", "augment", "epochs", "lovasz", "affinity",
                "depth_weight", "image_class_weight", "amp", "wire", "wire_int8_share", "wire_trim_share",
                "wire_drop_share", "depth_oracle", "init", "height_weights", "image_lovasz")


# network fields which a fine-tune (--init) may change: head_activation has no weights (a trained softplus
# head fine-tuned as silu keeps its quality: docs/RESULTS.md, "A cheaper activation in the occupancy head");
# decoder_refine may be turned on, its block starting as the identity (network/cafi.py, RefineBlock3d)
INIT_MAY_CHANGE = ("head_activation", "decoder_refine")
REFINE_WEIGHTS = "cafi.refine."  # the state-dict prefix of the block decoder_refine adds


def network_diffs(state: dict, model: MCOP, where: str, allowed: tuple[str, ...] = ()) -> list[str]:
    """What `model`'s network config has other than the checkpoint `state`'s, one 'field: ...' each,
    leaving out the fields `allowed` to differ."""
    saved = config_from_dict(state["config"])
    return [f"{f.name}: {getattr(saved, f.name)!r} in {where}, {getattr(model.cfg, f.name)!r} now"
            for f in dataclasses.fields(saved)
            if f.name not in allowed and getattr(saved, f.name) != getattr(model.cfg, f.name)]


def check_resumable(state: dict, model: MCOP, cfg: TrainConfig) -> None:
    """ValueError naming what differs when `cfg` would continue `state` with another model or schedule."""
    diffs = network_diffs(state, model, "the run")
    old = state.get("train", {})
    diffs += [f"{k}: {old[k]!r} in the run, {getattr(cfg, k)!r} now"
              for k in RESUME_FIXED if k in old and old[k] != getattr(cfg, k)]
    if diffs:
        raise ValueError(f"--resume continues {cfg.out} with other settings than it was started with ("
                         + "; ".join(diffs) + "); pass the original flags or choose another --out")


def load_init(model: MCOP, path: str) -> None:
    """`model` takes the weights of the checkpoint at `path` (--init), which must hold the same network
    but for the fields of INIT_MAY_CHANGE: a ValueError naming what differs otherwise. Only the weights:
    the optimizer and schedule start anew."""
    state = read_checkpoint(path)
    diffs = network_diffs(state, model, path, allowed=INIT_MAY_CHANGE)
    had_refine = config_from_dict(state["config"]).decoder_refine
    if had_refine and not model.cfg.decoder_refine:
        diffs.append(f"decoder_refine: True in {path}, False now (a fine-tune may add the block, not drop it)")
    if diffs:
        raise ValueError(f"--init {path} holds another network than these flags build (" + "; ".join(diffs)
                         + "); pass the flags it was trained with")
    missing, unexpected = model.load_state_dict(state["model"], strict=False)
    if model.cfg.decoder_refine and not had_refine:  # the block being added keeps its identity init
        missing = [k for k in missing if not k.startswith(REFINE_WEIGHTS)]
    if missing or unexpected:  # what strict loading would have refused
        raise ValueError(f"--init {path}: its weights do not fit this network (missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]})")


def loss_config(cfg: TrainConfig, ds) -> LossConfig:
    """The run's losses: class weights from the supervised voxels of `ds`, and with `height_weights`
    a factor per class and level from the same counts (losses.py)."""
    counts = supervised_counts(ds, cfg.collab)  # [7, Z]
    heights = height_weights(counts.tolist()) if cfg.height_weights else None
    return LossConfig(class_weight=class_weights(counts.sum(1).tolist()), height_weight=heights,
                      lovasz_weight=cfg.lovasz, affinity_weight=cfg.affinity, depth_weight=cfg.depth_weight,
                      image_class_weight=cfg.image_class_weight, image_lovasz_weight=cfg.image_lovasz)


def wire_config(cfg: TrainConfig) -> WireConfig | None:
    """The wire a run trains through, None without `cfg.wire`."""
    if not cfg.wire:
        return None
    return WireConfig(int8_share=cfg.wire_int8_share, trim_share=cfg.wire_trim_share, drop_share=cfg.wire_drop_share)


def train_step(net: torch.nn.Module, batch: dict, collab: bool, loss_cfg: LossConfig,
               wire: WireConfig | None = None, amp: bool = False,
               depth_oracle: bool = False) -> dict[str, torch.Tensor]:
    """Loss of one batch; `net` is the MCOP model or its DistributedDataParallel wrapper. With `amp`
    the forward runs under bfloat16 autocast (the anchors' projection stays float32: safe.py) and
    the losses in float32. With `depth_oracle` the batch's first-hit depth gates the attention
    (`MCOP.encode`'s known_depth)."""
    device = batch["images"].device.type
    known = batch["depth"] if depth_oracle else None
    with torch.autocast(device, dtype=torch.bfloat16, enabled=amp):
        out = net(batch["images"], batch["ego_to_pixel"], batch["world_from_ego"], batch["altitude"], collab, wire,
                  known)
    out = {k: v.float() if v.is_floating_point() else v for k, v in out.items()}
    supervision = batch["mask_swarm"] if collab else batch["mask_camera"]
    model = getattr(net, "module", net)
    depth = batch.get("depth")
    if depth is not None:  # [B, K, N, h, w] in what the depth head's bins measure
        depth = model.depth_target(depth.flatten(0, 2), batch["ego_to_pixel"].flatten(0, 2)).view_as(depth)
    return mcop_loss(out, batch["semantics"], supervision, batch["mask_camera"], batch["mask_swarm"],
                     model.cfg.query_downsample, loss_cfg, depth, model.cfg.depth_range, batch.get("image_class"))


def cosine(steps: int):
    """The learning-rate factor at each step: a cosine from 1 to 0 over `steps`, then 0."""
    return lambda s: 0.5 * (1 + math.cos(math.pi * min(s, steps) / steps))


def cpu_has_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (oneDNN's check: AVX512-BF16 or AMX), so autocast pays off."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    if cfg.depth_oracle and not (cfg.depth_bins and cfg.depth_attention):
        raise ValueError("--depth-oracle gates the depth-aware attention with the labels' depth: pass "
                         "--depth-bins N (and not --depth-attention off) with it")
    if cfg.image_lovasz and not cfg.image_classes:
        raise ValueError("--image-lovasz is a loss of the image class head: pass --image-classes on with it")
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank = torch.distributed.get_rank() if distributed else 0
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(cfg.seed)
    model = build_model(cfg)  # before anything is written: a network config it refuses leaves no run folder
    out = Path(cfg.out)
    resuming = cfg.resume and (out / "last.pt").is_file()
    if cfg.init and not resuming:  # a resumed run takes last.pt's weights
        load_init(model, cfg.init)
    out.mkdir(parents=True, exist_ok=True)

    if cfg.amp and device.type == "cpu" and not cpu_has_bf16():
        print("warning: --amp on, but this CPU has no native bfloat16 (AVX512-BF16 or AMX): autocast emulates it "
              "and steps are several times slower than float32 (5.4x on a 2-core AMD EPYC); use --amp off",
              file=sys.stderr)
    model = model.to(device)
    data = SwarmTorchDataset(cfg.data, "train", AugmentConfig() if cfg.augment else None, cfg.seed,
                             ModelInput.of(model.cfg),
                             model.cfg.depth_max if model.cfg.depth_bins or model.cfg.image_classes else None,
                             model.cfg.tall_vehicles)
    sampler = DistributedSampler(data, seed=cfg.seed) if distributed else None
    generator = torch.Generator().manual_seed(cfg.seed)
    loader = DataLoader(data, batch_size=cfg.batch_frames, shuffle=sampler is None, sampler=sampler,
                        num_workers=cfg.loader_workers, generator=generator, drop_last=True,
                        persistent_workers=False)
    net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
    lr = cfg.lr if cfg.lr is not None else DEFAULT_LR[cfg.preset]
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = len(loader)
    # the cosine spans every epoch and --max-steps only stops early, so a run stopped and resumed
    # follows the schedule of one that never stopped
    schedule = cfg.epochs * steps_per_epoch
    total = schedule if cfg.max_steps is None else min(cfg.max_steps, schedule)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine(schedule))
    step, epoch0, seconds0 = 0, 0, 0.0
    if resuming:
        state = read_checkpoint(out / "last.pt")
        check_resumable(state, model, cfg)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, epoch0, seconds0 = state["step"], state["epoch"], state.get("seconds", 0.0)
        torch.set_rng_state(state["torch_rng"])
    loss_cfg = loss_config(cfg, data.ds)
    wire = wire_config(cfg)
    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, unit="step", desc=f"train {Path(cfg.out).name}",
               disable=not progress or rank != 0)
    start = time.perf_counter() - seconds0
    log = (out / "log.jsonl").open("a")

    def save_last(epochs_done: int) -> None:
        """OUT/last.pt: what --resume continues, at `step` (inside epoch `epochs_done` or at its end)."""
        save_checkpoint(out / "last.pt", model, optimizer=opt.state_dict(), scheduler=sched.state_dict(),
                        step=step, epoch=epochs_done, seconds=time.perf_counter() - start,
                        torch_rng=torch.get_rng_state(), train=dataclasses.asdict(cfg))

    try:
        for epoch in range(epoch0, cfg.epochs):
            if step >= total:
                break
            data.epoch = epoch
            generator.manual_seed(cfg.seed + epoch)  # the same batch order for an epoch, resumed or not
            if sampler is not None:
                sampler.set_epoch(epoch)
            skip = step - epoch * steps_per_epoch  # batches of this epoch done before a resume
            model.train()
            for i, batch in enumerate(loader):
                if i < skip:
                    continue
                if step >= total:
                    break
                batch = {k: v.to(device) for k, v in batch.items()}
                losses = train_step(net, batch, cfg.collab, loss_cfg, wire, cfg.amp, cfg.depth_oracle)
                opt.zero_grad(set_to_none=True)
                losses["loss"].backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
                opt.step()
                sched.step()
                step += 1
                row = {k: round(float(v.detach()), 5) for k, v in losses.items()}
                if model.depth is not None and model.cfg.depth_attention:  # how far the attention trusts it (depth.py)
                    row["depth_sharpness"] = round(float(model.depth.sharpness.detach()), 5)
                bar.set_postfix(loss=row["loss"], seg=row["seg"])
                bar.update(1)
                if rank == 0 and (step % 10 == 0 or step == total):
                    log.write(json.dumps({"step": step, "epoch": epoch, "lr": sched.get_last_lr()[0], **row}) + "\n")
                    log.flush()
                inside = step < min(total, (epoch + 1) * steps_per_epoch)  # the epoch's end writes it below
                if rank == 0 and cfg.save_every and step % cfg.save_every == 0 and inside:
                    save_last(epoch)  # a run killed mid-epoch (a session's end) loses at most save_every steps
            finished = step >= (epoch + 1) * steps_per_epoch
            if rank == 0:
                save_last(epoch + 1 if finished else epoch)
    finally:
        bar.close()
        log.close()
    seconds = time.perf_counter() - start
    summary = {"steps": step, "seconds": round(seconds, 1), "device": str(device),
               "world_size": torch.distributed.get_world_size() if distributed else 1, "train": dataclasses.asdict(cfg)}
    if rank == 0:
        save_checkpoint(out / "model.pt", model, step=step, seconds=seconds, train=dataclasses.asdict(cfg))
        record = {**summary, "class_weight": loss_cfg.class_weight, "height_weight": loss_cfg.height_weight,
                  "lr": lr}
        (out / "train.json").write_text(json.dumps(record, indent=1) + "\n")
    if distributed:
        torch.distributed.destroy_process_group()
    return summary
