"""The scene bootstrap of `mcop-edge compare` against hand-computed figures (models/scene_bootstrap.py)."""

import numpy as np
import pytest

from mcop_edge.models.scene_bootstrap import (
    Figure,
    SceneBootstrapError,
    compare,
    figure_values,
    resample_scenes,
    scene_matrices,
)
from mcop_edge.runtime.classes import CLASS_NAMES
from mcop_edge.runtime.miou import iou_per_class, mean_iou

VEHICLE, FREE = CLASS_NAMES.index("vehicle"), CLASS_NAMES.index("free")
SETTINGS = ("single_in_mask_camera", "single_in_mask_swarm", "collaborative_in_mask_swarm")


def _cm(tp: int, fp: int, fn: int) -> list[list[int]]:
    """A scene with vehicle and free voxels only: tp vehicles found, fp free voxels called vehicle, fn
    vehicles called free, and 10 free voxels called free."""
    cm = np.zeros((7, 7), dtype=np.int64)
    cm[VEHICLE, VEHICLE], cm[FREE, VEHICLE], cm[VEHICLE, FREE], cm[FREE, FREE] = tp, fp, fn, 10
    return cm.tolist()


def _result(**scenes) -> dict:
    """An eval result whose every setting has the given scene matrices."""
    return {"split": "val", "per_scene": {name: {s: cm for s in SETTINGS} for name, cm in scenes.items()}}


# scene a: vehicle IoU 3 / 4; scene b: 1 / 4 for the base model, 3 / 4 for the other
BASE = _result(a=_cm(3, 1, 0), b=_cm(1, 0, 3))
OTHER = _result(a=_cm(3, 1, 0), b=_cm(3, 0, 1))
WITH_PEERS = "collaborative_in_mask_swarm"


def test_a_resample_pools_its_scenes_matrices_and_the_first_is_every_scene_once():
    names, cms = scene_matrices(BASE, WITH_PEERS)
    assert names == ["a", "b"] and cms.shape == (2, 7, 7)
    draws = np.array([[0, 1], [0, 0], [1, 1], [1, 0]])
    vehicle = figure_values(cms, draws, Figure(WITH_PEERS, VEHICLE))
    np.testing.assert_allclose(vehicle, [50.0, 75.0, 25.0, 50.0])  # 4 / 8, 6 / 8, 2 / 8
    # the mIoU leaves out the classes in neither truth nor prediction: here vehicle alone
    np.testing.assert_allclose(figure_values(cms, draws, Figure(WITH_PEERS)), vehicle)
    assert np.isnan(figure_values(cms, draws, Figure(WITH_PEERS, CLASS_NAMES.index("road")))).all()
    pooled = cms.sum(0)  # the first draw is the evaluated figure, as runtime/miou.py computes it
    assert figure_values(cms, draws[:1], Figure(WITH_PEERS))[0] == pytest.approx(100 * mean_iou(pooled))
    stacked = iou_per_class(np.stack([pooled, cms[0]]))  # [2, C]: one IoU row per matrix
    np.testing.assert_allclose(stacked, [iou_per_class(pooled), iou_per_class(cms[0])])

    again = resample_scenes(2, 4000, seed=5)
    assert (again[0] == [0, 1]).all() and (again == resample_scenes(2, 4000, seed=5)).all()
    values = figure_values(cms, again, Figure(WITH_PEERS, VEHICLE))
    assert set(np.round(values, 6)) == {25.0, 50.0, 75.0}
    assert np.mean(values == 50.0) == pytest.approx(0.5, abs=0.03)  # ab or ba: half the draws


def test_compare_gives_the_paired_difference_over_the_same_resamples():
    r = compare([BASE], [OTHER], ["base.json"], ["other.json"], resamples=4000, seed=1)
    assert r["scenes"] == ["a", "b"] and r["base"] == ["base.json"]
    row = next(f for f in r["figures"] if f["setting"] == WITH_PEERS and f["class"] == "vehicle")
    assert (row["base"], row["other"], row["difference"]) == (50.0, 75.0, 25.0)
    assert row["base_interval"] == (25.0, 75.0) and row["other_interval"] == (75.0, 75.0)
    # aa: 75 − 75 = 0 (a quarter of the draws); ab, ba: 75 − 50; bb: 75 − 25
    assert row["difference_interval"] == (0.0, 50.0)
    assert row["other_higher"] == pytest.approx(0.75, abs=0.03)
    assert row["per_scene"] == {"base": [75.0, 25.0], "other": [75.0, 75.0]}  # scenes a and b on their own
    road = next(f for f in r["figures"] if f["class"] == "road")
    assert road["difference"] is None and road["difference_interval"] == (None, None) and road["other_higher"] is None

    same = compare([BASE], [BASE], ["x"], ["y"], resamples=200)
    assert all(f["difference"] in (0.0, None) and f["other_higher"] in (0.0, None) for f in same["figures"])

    assert not r["runs_resampled"] and "difference_interval_with_runs" not in row  # one run a side

    # two runs on one side: each resample's figure is their mean (50 and 75 on ab)
    mixed = compare([BASE, OTHER], [OTHER], ["s0", "s1"], ["o"], resamples=4000)
    row = next(f for f in mixed["figures"] if f["setting"] == WITH_PEERS and f["class"] == "vehicle")
    assert row["base"] == 62.5 and row["difference"] == 12.5 and mixed["runs_resampled"]
    assert row["difference_interval"] == (0.0, 25.0)  # aa 0, ab 12.5, bb (25 + 75) / 2 → 25
    # the runs drawn too: base's mean is of (BASE, BASE), (BASE, OTHER) or (OTHER, OTHER), so on bb
    # the difference is 50, 25 or 0, and on ab 25, 12.5 or 0
    assert row["difference_interval_with_runs"] == (0.0, 50.0)
    assert row["other_higher_with_runs"] == pytest.approx(1 - 1 / 4 - 3 / 4 * 1 / 4, abs=0.03)  # aa, or OTHER twice


def test_compare_refuses_what_it_cannot_pair():
    with pytest.raises(SceneBootstrapError, match="no per-scene confusion matrices"):
        compare([{"split": "val"}], [OTHER], ["old.json"], ["o"])
    with pytest.raises(SceneBootstrapError, match="other scenes"):
        compare([BASE], [_result(a=_cm(1, 1, 1), c=_cm(1, 1, 1))], ["b"], ["c.json"])
    with pytest.raises(SceneBootstrapError, match="different numbers of frames: b 10, c.json 4"):
        compare([{**BASE, "frames": 10}], [{**OTHER, "frames": 4}], ["b"], ["c.json"])
    with pytest.raises(SceneBootstrapError, match="square count matrices"):
        scene_matrices(_result(a=[[1, 2], [3, 4]]), WITH_PEERS)
    with pytest.raises(SceneBootstrapError, match="no readable"):
        scene_matrices({"per_scene": {"a": {"single_in_mask_camera": []}}}, WITH_PEERS)
    with pytest.raises(ValueError, match="at least one scene"):
        resample_scenes(0, 10, 0)
