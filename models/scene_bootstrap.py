"""How much of a difference between two models' eval figures the split's scenes alone could make.

A split has few scenes (the tiny benchmark's validation split: 5 towns), and a figure over them is
pooled from their confusion matrices. Resampling the scenes with replacement and pooling again
gives the spread the choice of scenes makes; resampling the same scenes for both models gives the
spread of their difference (a paired bootstrap). With several runs per model (seeds), each
resample's figure is their mean, so the seeds' mean is compared, and a second interval draws the
runs with replacement too, on every scene draw: the seeds' spread joined to the scenes'.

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
    return figure_of(pooled_ious(cms, draws), figure)


def pooled_ious(cms: np.ndarray, draws: np.ndarray) -> np.ndarray:
    """Per-class IoUs of each resample's scenes pooled: [R, C]. cms [S, C, C], draws [R, S]."""
    return iou_per_class(cms[draws].sum(1))


def figure_of(iou: np.ndarray, figure: Figure) -> np.ndarray:
    """The figure in points from per-class IoUs [..., C]: that class's, or the mIoU over SEMANTIC_IDS
    of the classes that are defined (NaN where none is) → [...]."""
    if figure.class_id is not None:
        return 100 * iou[..., figure.class_id]
    sem = iou[..., list(SEMANTIC_IDS)]  # [..., 6]
    seen = ~np.isnan(sem)
    return np.where(seen.any(-1), 100 * np.where(seen, sem, 0).sum(-1) / np.maximum(seen.sum(-1), 1), np.nan)


def side_ious(results: list[dict], names: list[str], settings: set[str], draws: np.ndarray,
              scenes: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per setting, the per-class IoUs of each of a side's runs (seeds) on each resample [n, R, C]
    and on each scene alone [n, S, C]: every run's matrices read and pooled once."""
    out = {}
    for setting in settings:
        pooled, alone = [], []
        for result, name in zip(results, names):
            own, cms = scene_matrices(result, setting, name)
            if own != scenes:
                raise SceneBootstrapError(f"{name} was evaluated on other scenes than {names[0]}: "
                                          f"{', '.join(own)} against {', '.join(scenes)}")
            pooled.append(pooled_ious(cms, draws))  # [R, C]
            alone.append(iou_per_class(cms))  # [S, C]
        out[setting] = np.stack(pooled), np.stack(alone)
    return out


def resample_runs(values: np.ndarray, seed: int) -> np.ndarray:
    """values [n, R] of n runs: on each resample, the mean of n runs drawn with replacement [R], so
    that the seeds' spread joins the scenes'. The first resample takes every run once."""
    n, R = values.shape
    pick = np.random.default_rng(seed).integers(0, n, size=(R, n))
    pick[0] = np.arange(n)
    return values[pick, np.arange(R)[:, None]].mean(1)  # [R]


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
    (`per_scene`, in the order of `scenes`). Where a side has several runs, also the difference's
    interval and share when each side's runs are drawn with replacement on every scene draw
    (`…_with_runs`): the seeds' spread and the scenes' together. Every run must cover the same scenes,
    frames and split."""
    if not base or not other:
        raise SceneBootstrapError("compare needs at least one eval JSON on each side")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    names = base_names + other_names
    for key, what in (("split", "splits"), ("frames", "numbers of frames")):  # the same scenes need not be enough
        seen = {name: r.get(key) for r, name in zip(base + other, names)}
        if len(set(seen.values()) - {None}) > 1:
            raise SceneBootstrapError(f"the eval JSONs scored different {what}: "
                                      + ", ".join(f"{name} {v}" for name, v in seen.items()))
    scenes, _ = scene_matrices(base[0], figures[0].setting, base_names[0])
    draws = resample_scenes(len(scenes), resamples, seed)
    settings = {fig.setting for fig in figures}
    b_ious = side_ious(base, base_names, settings, draws, scenes)
    o_ious = side_ious(other, other_names, settings, draws, scenes)
    with_runs = len(base) > 1 or len(other) > 1  # then the runs are resampled too, for a second interval
    rows = []
    for fig in figures:
        (b_pooled, b_alone), (o_pooled, o_alone) = b_ious[fig.setting], o_ious[fig.setting]
        b_runs, o_runs = figure_of(b_pooled, fig), figure_of(o_pooled, fig)  # [n, R]
        b, o = b_runs.mean(0), o_runs.mean(0)  # [R]
        diff = o - b
        row = {"figure": fig.label, "setting": fig.setting,
               "class": None if fig.class_id is None else CLASS_NAMES[fig.class_id],
               "base": _round(b[0]), "other": _round(o[0]), "difference": _round(diff[0]),
               "base_interval": _interval(b, level), "other_interval": _interval(o, level),
               "difference_interval": _interval(diff, level), "other_higher": _share_higher(diff),
               "per_scene": {side: [_round(v) for v in figure_of(alone, fig).mean(0)]
                             for side, alone in (("base", b_alone), ("other", o_alone))}}
        if with_runs:  # the same scene draws, and each side's runs drawn with replacement on each
            diff_runs = resample_runs(o_runs, seed + 2) - resample_runs(b_runs, seed + 1)
            row |= {"difference_interval_with_runs": _interval(diff_runs, level),
                    "other_higher_with_runs": _share_higher(diff_runs)}
        rows.append(row)
    return {"scenes": scenes, "resamples": resamples, "seed": seed, "level": level,
            "base": base_names, "other": other_names, "runs_resampled": with_runs, "figures": rows}


def _share_higher(diff: np.ndarray) -> float | None:
    """The share of the resamples, where the difference is defined, in which it is positive."""
    both = np.isfinite(diff)
    return round(float((diff[both] > 0).mean()), 4) if both.any() else None


def _round(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 3)
