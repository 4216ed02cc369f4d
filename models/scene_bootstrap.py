"""How much of a difference between two models' eval figures the split's scenes alone could make.

A split has few scenes (the tiny benchmark's validation split: 5 towns), and a figure over them is
pooled from their confusion matrices. Resampling the scenes with replacement and pooling again
gives the spread the choice of scenes makes; resampling the same scenes for both models gives the
spread of their difference (a paired bootstrap). With several runs per model (seeds), each
resample's figure is their mean, so the seeds' mean is compared; the interval is over scenes only,
not over seeds.

`mcop-edge eval … --json` (of a checkpoint or of exported graphs) writes the matrices
(`per_scene`); `mcop-edge compare` reads them. Pure numpy, no torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES, SEMANTIC_IDS
from mcop_edge.runtime.miou import iou_per_class

# the eval JSON's pooled figures, in the order `compare` reports them
SETTINGS = {"single_in_mask_camera": "alone, mask_camera", "single_in_mask_swarm": "alone, mask_swarm",
            "collaborative_in_mask_swarm": "with peers, mask_swarm"}


@dataclass(frozen=True)
class Figure:
    setting: str  # a key of SETTINGS
    class_id: int | None = None  # None: the mIoU over SEMANTIC_IDS; else that class's IoU

    @property
    def label(self) -> str:
        what = "mIoU" if self.class_id is None else CLASS_NAMES[self.class_id]
        return f"{what}, {SETTINGS[self.setting]}"


DEFAULT_FIGURES = (*(Figure(s) for s in SETTINGS),
                   *(Figure("collaborative_in_mask_swarm", c) for c in SEMANTIC_IDS))


class SceneBootstrapError(ValueError):
    """An eval JSON that cannot be compared: no per-scene matrices, or other scenes than the rest."""


def scene_matrices(result: dict, setting: str, name: str = "eval JSON") -> tuple[list[str], np.ndarray]:
    """The scenes (sorted) and their confusion matrices int64 [S, C, C] of one setting of an eval
    result (`mcop-edge eval … --json`)."""
    scenes = result.get("per_scene")
    if not isinstance(scenes, dict) or not scenes:
        raise SceneBootstrapError(f"{name} has no per-scene confusion matrices: write it again with "
                                  "`mcop-edge eval … --json` (evaluations written before `compare` "
                                  "existed lack them)")
    names = sorted(scenes)
    try:
        cms = np.array([scenes[s][setting] for s in names], dtype=np.int64)
    except (KeyError, TypeError, ValueError) as e:
        raise SceneBootstrapError(f"{name}: per_scene has no readable {setting!r} matrices ({e})") from None
    if cms.ndim != 3 or cms.shape[1] != cms.shape[2] or cms.shape[1] <= max(SEMANTIC_IDS) or (cms < 0).any():
        raise SceneBootstrapError(f"{name}: per_scene {setting!r} must be square count matrices per scene, "
                                  f"got shape {cms.shape}")
    return names, cms


def resample_scenes(scenes: int, resamples: int, seed: int) -> np.ndarray:
    """Indices int [R, S]: `resamples` draws of `scenes` scenes with replacement. The first row is
    every scene once (the figure as evaluated)."""
    if scenes < 1 or resamples < 1:
        raise ValueError(f"need at least one scene and one resample, got {scenes} and {resamples}")
    draws = np.random.default_rng(seed).integers(0, scenes, size=(resamples, scenes))
    draws[0] = np.arange(scenes)
    return draws


def figure_values(cms: np.ndarray, draws: np.ndarray, figure: Figure) -> np.ndarray:
    """The figure, in points (IoU × 100), on each resample: float64 [R]; NaN where it is undefined
    (a class in neither truth nor prediction of the resampled scenes). cms [S, C, C], draws [R, S]."""
    iou = iou_per_class(cms[draws].sum(1))  # [R, C]: each resample's scenes pooled
    if figure.class_id is not None:
        return 100 * iou[:, figure.class_id]
    sem = iou[:, list(SEMANTIC_IDS)]  # [R, 6]
    seen = ~np.isnan(sem)
    return np.where(seen.any(1), 100 * np.where(seen, sem, 0).sum(1) / np.maximum(seen.sum(1), 1), np.nan)


def group_values(results: list[dict], names: list[str], figure: Figure, draws: np.ndarray,
                 scenes: list[str]) -> np.ndarray:
    """The mean over a group's runs (seeds) of the figure on each resample: [R]."""
    values = []
    for result, name in zip(results, names):
        own, cms = scene_matrices(result, figure.setting, name)
        if own != scenes:
            raise SceneBootstrapError(f"{name} was evaluated on other scenes than {names[0]}: "
                                      f"{', '.join(own)} against {', '.join(scenes)}")
        values.append(figure_values(cms, draws, figure))
    return np.mean(values, axis=0)


def _interval(values: np.ndarray, level: float) -> tuple[float | None, float | None]:
    """The central `level` interval of the finite values, None where none are."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        return None, None
    lo, hi = np.percentile(finite, [50 * (1 - level), 50 * (1 + level)])
    return round(float(lo), 3), round(float(hi), 3)


def compare(base: list[dict], other: list[dict], base_names: list[str], other_names: list[str],
            figures: tuple[Figure, ...] = DEFAULT_FIGURES, resamples: int = 2000, seed: int = 0,
            level: float = 0.95) -> dict:
    """Per figure: each group's mean over its runs on the evaluated scenes, its `level` interval over
    resampled scenes, the difference other − base with its interval over the same resamples and
    the share of resamples in which other is higher, and each group's figure on each scene alone
    (`per_scene`, in the order of `scenes`). Every run must cover the same scenes."""
    if not base or not other:
        raise SceneBootstrapError("compare needs at least one eval JSON on each side")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    frames = {name: r.get("frames") for r, name in zip(base + other, base_names + other_names)}
    if len(set(frames.values())) > 1:  # the same scenes, but not the same frames of them (eval --max-frames)
        raise SceneBootstrapError("the eval JSONs scored different numbers of frames: "
                                  + ", ".join(f"{name} {n}" for name, n in frames.items()))
    scenes, _ = scene_matrices(base[0], figures[0].setting, base_names[0])
    draws = resample_scenes(len(scenes), resamples, seed)
    alone = np.arange(len(scenes))[:, None]  # [S, 1]: each scene on its own
    rows = []
    for fig in figures:
        b = group_values(base, base_names, fig, draws, scenes)  # [R]
        o = group_values(other, other_names, fig, draws, scenes)
        diff = o - b
        both = np.isfinite(diff)
        rows.append({"figure": fig.label, "setting": fig.setting,
                     "class": None if fig.class_id is None else CLASS_NAMES[fig.class_id],
                     "base": _round(b[0]), "other": _round(o[0]), "difference": _round(diff[0]),
                     "base_interval": _interval(b, level), "other_interval": _interval(o, level),
                     "difference_interval": _interval(diff, level),
                     "other_higher": round(float((diff[both] > 0).mean()), 4) if both.any() else None,
                     "per_scene": {side: [_round(v) for v in group_values(runs, names, fig, alone, scenes)]
                                   for side, runs, names in (("base", base, base_names),
                                                             ("other", other, other_names))}})
    return {"scenes": scenes, "resamples": resamples, "seed": seed, "level": level,
            "base": base_names, "other": other_names, "figures": rows}


def _round(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 3)
