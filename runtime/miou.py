"""Occupancy metrics (numpy): confusion matrix over frames, per-class IoU, mIoU and geometric IoU.

Conventions (Occ3D, docs/ARCHITECTURE.md §2): voxels outside the evaluation mask are ignored; mIoU averages the
IoU of ids 0–5 (free excluded); a class absent from both prediction and ground truth has IoU NaN and
is left out of the mean; geometric IoU scores occupied (any id but free) against free.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .classes import CLASS_NAMES, FREE, NUM_CLASSES, SEMANTIC_IDS


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                     num_classes: int = NUM_CLASSES) -> np.ndarray:
    """Counts int64 [C, C] with rows = ground truth and columns = prediction, inside `mask`."""
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from ground truth shape {gt.shape}")
    if mask is None:
        mask = np.ones(gt.shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != gt.shape or mask.dtype != bool:
        raise ValueError(f"mask must be bool with shape {gt.shape}, got {mask.dtype} {mask.shape}")
    p, g = pred[mask].astype(np.int64), gt[mask].astype(np.int64)
    for name, a in (("prediction", p), ("ground truth", g)):
        if a.size and (a.min() < 0 or a.max() >= num_classes):
            raise ValueError(f"{name} labels must be in 0..{num_classes - 1}, got {a.min()}..{a.max()}")
    return np.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def iou_per_class(cm: np.ndarray) -> np.ndarray:
    """IoU float64 [..., C] = TP / (TP + FP + FN) of confusion matrices [..., C, C]; NaN where a class
    is in neither prediction nor truth."""
    tp = np.diagonal(cm, axis1=-2, axis2=-1).astype(np.float64)
    denom = cm.sum(axis=-2) + cm.sum(axis=-1) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(denom > 0, tp / np.maximum(denom, 1), np.nan)


def precision_recall(cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per class float64 [C]: precision TP / predicted and recall TP / true (NaN where the class was
    never predicted, or never true). A class predicted far more often than it is true has a low
    precision: what IoU alone does not say."""
    tp = np.diag(cm).astype(np.float64)
    predicted, true = cm.sum(axis=0), cm.sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (np.where(predicted > 0, tp / np.maximum(predicted, 1), np.nan),
                np.where(true > 0, tp / np.maximum(true, 1), np.nan))


def mean_iou(cm: np.ndarray, class_ids: tuple[int, ...] = SEMANTIC_IDS) -> float:
    """Mean IoU over `class_ids` ignoring NaN classes; NaN if every one of them is NaN."""
    ious = iou_per_class(cm)[list(class_ids)]
    return float(np.nanmean(ious)) if np.any(~np.isnan(ious)) else float("nan")


def geometric_iou(cm: np.ndarray, free_id: int = FREE) -> float:
    """IoU of the occupied class (every id but `free_id`) against free; NaN if nothing is occupied."""
    occ = np.ones(cm.shape[0], dtype=bool)
    occ[free_id] = False
    tp = cm[np.ix_(occ, occ)].sum()
    fp = cm[free_id, occ].sum()  # truth free, predicted occupied
    fn = cm[occ, free_id].sum()  # truth occupied, predicted free
    denom = tp + fp + fn
    return float(tp / denom) if denom > 0 else float("nan")


@dataclass
class OccupancyMetrics:
    """Accumulates a confusion matrix over frames and reports IoU figures."""

    num_classes: int = NUM_CLASSES
    cm: np.ndarray = field(default=None)  # type: ignore[assignment]
    frames: int = 0

    def __post_init__(self) -> None:
        if self.cm is None:
            self.cm = np.zeros((self.num_classes, self.num_classes), dtype=np.int64)

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add one frame (any shape, e.g. [X, Y, Z]) evaluated inside `mask`."""
        self.cm += confusion_matrix(pred, gt, mask, self.num_classes)
        self.frames += 1

    def summary(self) -> dict:
        """JSON-ready figures: per-class IoU, precision and recall by name (None for NaN), mIoU,
        geometric IoU, voxel count, and the confusion matrix {true class: {predicted class: voxels}}
        over every class, free included (where a class's false positives really are)."""
        ious = iou_per_class(self.cm)
        precision, recall = precision_recall(self.cm)

        def clean(x: float) -> float | None:
            return None if np.isnan(x) else round(float(x), 6)

        return {
            "iou": {CLASS_NAMES[c]: clean(ious[c]) for c in SEMANTIC_IDS},
            "precision": {CLASS_NAMES[c]: clean(precision[c]) for c in SEMANTIC_IDS},
            "recall": {CLASS_NAMES[c]: clean(recall[c]) for c in SEMANTIC_IDS},
            "miou": clean(mean_iou(self.cm)),
            "geometric_iou": clean(geometric_iou(self.cm)),
            "voxels": int(self.cm.sum()),
            "frames": self.frames,
            "confusion": {CLASS_NAMES[t]: {CLASS_NAMES[p]: int(self.cm[t, p]) for p in range(self.num_classes)}
                          for t in range(self.num_classes)},
        }


class SceneMetrics:
    """An OccupancyMetrics per scene: pooled, the figures over every frame; per scene, what
    `mcop-edge compare` resamples (models/scene_bootstrap.py)."""

    def __init__(self, num_classes: int = NUM_CLASSES) -> None:
        self.num_classes = num_classes
        self.by_scene: dict[str, OccupancyMetrics] = {}

    def update(self, scene: str, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        self.by_scene.setdefault(scene, OccupancyMetrics(self.num_classes)).update(pred, gt, mask)

    def pooled(self) -> OccupancyMetrics:
        """Every scene's frames in one OccupancyMetrics."""
        total = OccupancyMetrics(self.num_classes)
        for m in self.by_scene.values():
            total.cm += m.cm
            total.frames += m.frames
        return total

    def confusions(self) -> dict[str, list[list[int]]]:
        """{scene: the [C, C] counts as lists}, rows true, columns predicted."""
        return {scene: m.cm.tolist() for scene, m in self.by_scene.items()}


def per_scene_json(figures: dict[str, dict[str, list[list[int]]]]) -> dict[str, dict[str, list[list[int]]]]:
    """{figure: {scene: counts}} → {scene: {figure: counts}}, an eval JSON's `per_scene`."""
    scenes = dict.fromkeys(s for by_scene in figures.values() for s in by_scene)
    return {s: {name: by_scene[s] for name, by_scene in figures.items() if s in by_scene} for s in scenes}
