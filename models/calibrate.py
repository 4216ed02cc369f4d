"""`mcop-edge calibrate`: per-class offsets on the head's logits, fitted on training frames, that
undo the training losses' lean towards the raised classes.

The focal loss weighs free space about 0.18 against 1.0–1.3 for the other classes
(`losses.class_weights`), and Lovász-softmax averages IoU over the classes present. A model
trained so over-predicts what is rare: the bundled one's building, vegetation and vehicle
voxels are 25 %, 28 % and 4.5 % right at recalls of 63 %, 74 % and 45 % (docs/RESULTS.md). IoU
wants precision and recall balanced. Adding δ_c to class c's logit before the argmax moves the
decision boundaries without retraining:

    label = argmax_c (logit_c + δ_c),   δ_free = 0 (only differences matter)

δ is fitted by coordinate ascent on the mean of the two figures the model is judged by, on the
frames of one split (train by default): mIoU alone inside mask_camera and with peers inside
mask_swarm. It is folded into the bias of the head's last layer, so the exported fusion graph
carries it at no cost, and the DMPG masks, the transmissions and their bytes do not change.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mcop_edge.runtime.classes import CLASS_NAMES, FREE, NUM_CLASSES
from mcop_edge.runtime.miou import confusion_matrix, mean_iou

from .checkpoint import load_model, save_checkpoint
from .data.source import ModelInput, open_dataset, spread
from .evaluate import encode_frame
from .network.mcop import MCOP

STEPS = (1.0, 0.5, 0.25)  # coordinate ascent: each class tries δ_c + k·step, k = ±1..±4, at each step size


@dataclass(frozen=True)
class CalibrateConfig:
    data: str
    checkpoint: str
    out: str  # the calibrated checkpoint (never the input)
    split: str = "train"
    max_frames: int | None = 25


@dataclass(frozen=True)
class Voxels:
    """Logits float32 [V, classes] and labels uint8 [V] of the voxels inside one evaluation mask."""

    logits: np.ndarray
    labels: np.ndarray


def collect(model: MCOP, ds, keys: list, progress: bool = True) -> dict[str, Voxels]:
    """The head's logits on `keys` of `ds`: "alone" inside mask_camera, "together" (with peers, the
    model's DMPG) inside mask_swarm; each frame's UAVs encoded once."""
    from tqdm import tqdm

    parts: dict[str, tuple[list, list]] = {"alone": ([], []), "together": ([], [])}
    model.eval()
    with torch.no_grad():
        for scene, frame in tqdm(keys, desc="calibrate", unit="frame", disable=not progress):
            f = ds.load(scene, frame)
            enc, world, altitude = encode_frame(model, f)
            for name, collaborate, masks in (("alone", False, f.mask_camera), ("together", True, f.mask_swarm)):
                logits = model.exchange(enc, world, altitude, collaborate)["logits"][0]  # [K, C, Z, Y, X]
                xyz = logits.permute(0, 4, 3, 2, 1).numpy()  # [K, X, Y, Z, C]
                for k in range(f.num_uavs):
                    parts[name][0].append(xyz[k][masks[k]])
                    parts[name][1].append(f.semantics[k][masks[k]])
    return {name: Voxels(np.concatenate(lg), np.concatenate(lb)) for name, (lg, lb) in parts.items()}


def miou_with(v: Voxels, offsets: np.ndarray) -> float:
    """mIoU of argmax(logits + offsets) against the labels (the semantic classes, free excluded)."""
    pred = (v.logits + offsets.astype(np.float32)).argmax(1)
    return mean_iou(confusion_matrix(pred, v.labels))


def objective(sets: list[Voxels], offsets: np.ndarray) -> float:
    return float(np.mean([miou_with(v, offsets) for v in sets]))


@dataclass(frozen=True)
class Rival:
    """Class c at the current offsets, against the best other class per voxel: c's logit float32 [V],
    the other class's score (logit + δ) float32 [V] and id uint8 [V], whether c is the lower id (c
    wins a tie) [V], and each voxel's row in the confusion matrix (label · classes, uint8) [V]."""

    own: np.ndarray
    score: np.ndarray
    label: np.ndarray
    wins_tie: np.ndarray
    row: np.ndarray


def rival(v: Voxels, offsets: np.ndarray, c: int) -> Rival:
    s = v.logits + offsets.astype(np.float32)  # [V, classes]
    s[:, c] = -np.inf
    label = s.argmax(1)
    return Rival(np.ascontiguousarray(v.logits[:, c]), s[np.arange(len(s)), label], label.astype(np.uint8),
                 c < label, v.labels * np.uint8(NUM_CLASSES))


def miou_moving(r: Rival, c: int, offset_c: float) -> float:
    """`miou_with` when only class c's offset differs from those `r` was taken at, and is `offset_c`:
    the same argmax (the lower id wins a tie) on [V] arrays, about 6 times faster than on [V, classes]."""
    s_c = r.own + np.float32(offset_c)
    wins = (s_c > r.score) | ((s_c == r.score) & r.wins_tie)
    pred = np.where(wins, np.uint8(c), r.label)
    cm = np.bincount(r.row + pred, minlength=NUM_CLASSES * NUM_CLASSES).reshape(NUM_CLASSES, NUM_CLASSES)
    return mean_iou(cm)


def fit_offsets(sets: list[Voxels], steps: tuple[float, ...] = STEPS) -> tuple[np.ndarray, float]:
    """Coordinate ascent from δ = 0 on the mean mIoU over `sets`; δ_free stays 0. Returns δ [classes]
    and its objective, which is never below that of δ = 0 (a move is kept only when it is better).
    While class c moves the others stay, so their best score per voxel is taken once per visit."""
    offsets = np.zeros(NUM_CLASSES, np.float64)
    best = objective(sets, offsets)
    for step in steps:
        improved = True
        while improved:
            improved = False
            for c in range(NUM_CLASSES):
                if c == FREE:
                    continue
                rivals = [rival(v, offsets, c) for v in sets]
                for k in (-4, -3, -2, -1, 1, 2, 3, 4):
                    trial = offsets[c] + k * step
                    score = float(np.mean([miou_moving(r, c, trial) for r in rivals]))
                    if score > best + 1e-9:
                        offsets[c], best, improved = trial, score, True
    return offsets, best


def apply_offsets(model: MCOP, offsets: np.ndarray) -> None:
    """Fold δ into the bias of the head's last layer (so the exported fusion graph has it)."""
    last = model.head.mlp[-1]
    with torch.no_grad():
        last.bias += torch.as_tensor(offsets, dtype=last.bias.dtype)


def calibrate(cfg: CalibrateConfig, progress: bool = True) -> dict:
    if Path(cfg.out).resolve() == Path(cfg.checkpoint).resolve():
        raise ValueError(f"--out {cfg.out} is the input checkpoint; write the calibrated one beside it")
    model, state = load_model(cfg.checkpoint)
    ds = open_dataset(cfg.data, split=cfg.split, fit=ModelInput.of(model.cfg))
    keys = spread(ds.keys, cfg.max_frames)  # over the split's scenes, not its first two or three
    if not keys:
        raise ValueError(f"{cfg.data} has no {cfg.split} frames")
    voxels = collect(model, ds, keys, progress)
    sets = [voxels["alone"], voxels["together"]]
    offsets, _ = fit_offsets(sets)
    zero = np.zeros(NUM_CLASSES)
    before = {name: round(100 * miou_with(v, zero), 3) for name, v in voxels.items()}
    after = {name: round(100 * miou_with(v, offsets), 3) for name, v in voxels.items()}
    previous = state.get("calibration", {}).get("offsets")
    total = offsets + (np.array([previous[n] for n in CLASS_NAMES]) if previous else 0.0)
    report = {"checkpoint": cfg.checkpoint, "out": cfg.out, "split": cfg.split, "frames": len(keys),
              "scenes": len({scene for scene, _ in keys}),
              "offsets": {n: round(float(d), 3) for n, d in zip(CLASS_NAMES, offsets)},
              "miou_before": before, "miou_after": after,
              "voxels": {name: int(v.labels.size) for name, v in voxels.items()}}
    apply_offsets(model, offsets)
    extra = {k: v for k, v in state.items() if k not in ("format", "config", "model")}
    extra["calibration"] = {**report, "offsets": {n: float(d) for n, d in zip(CLASS_NAMES, total)}}
    Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(cfg.out, model, **extra)
    return report
