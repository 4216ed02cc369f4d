"""Metrics against hand-computed cases."""

import math

import numpy as np
import pytest

from mcop_edge.runtime.classes import FREE
from mcop_edge.runtime.miou import (
    OccupancyMetrics,
    SceneMetrics,
    confusion_matrix,
    geometric_iou,
    iou_per_class,
    mean_iou,
    per_scene_json,
    precision_recall,
)


def test_confusion_matrix_counts_rows_truth_columns_prediction():
    gt = np.array([0, 0, 1, 1, 6, 6])
    pred = np.array([0, 1, 1, 1, 6, 0])
    cm = confusion_matrix(pred, gt)
    assert cm[0, 0] == 1 and cm[0, 1] == 1 and cm[1, 1] == 2 and cm[6, 6] == 1 and cm[6, 0] == 1
    assert cm.sum() == 6


def test_iou_hand_computed():
    # class 0: TP 1, FP 1 (gt 6 -> pred 0), FN 1 (gt 0 -> pred 1): IoU 1/3
    # class 1: TP 2, FP 1, FN 0: IoU 2/3
    gt = np.array([0, 0, 1, 1, 6, 6])
    pred = np.array([0, 1, 1, 1, 6, 0])
    ious = iou_per_class(confusion_matrix(pred, gt))
    assert ious[0] == pytest.approx(1 / 3)
    assert ious[1] == pytest.approx(2 / 3)
    assert ious[6] == pytest.approx(1 / 2)
    assert all(math.isnan(ious[c]) for c in (2, 3, 4, 5))  # absent from both: NaN
    assert mean_iou(confusion_matrix(pred, gt)) == pytest.approx((1 / 3 + 2 / 3) / 2)  # NaN classes left out


def test_precision_and_recall_hand_computed():
    # class 0: predicted twice (one right), true twice (one found): 1/2, 1/2
    # class 1: predicted three times (two right), true twice (both found): 2/3, 1
    gt = np.array([0, 0, 1, 1, 6, 6])
    pred = np.array([0, 1, 1, 1, 6, 0])
    precision, recall = precision_recall(confusion_matrix(pred, gt))
    assert (precision[0], recall[0]) == (pytest.approx(1 / 2), pytest.approx(1 / 2))
    assert (precision[1], recall[1]) == (pytest.approx(2 / 3), pytest.approx(1.0))
    assert math.isnan(precision[2]) and math.isnan(recall[2])  # never predicted, never true
    m = OccupancyMetrics()
    m.update(pred, gt)
    s = m.summary()
    assert s["precision"]["ground"] == pytest.approx(2 / 3, abs=1e-6) and s["recall"]["ground"] == 1.0
    assert s["precision"]["building"] is None


def test_geometric_iou_occupied_vs_free():
    gt = np.array([0, 0, 1, 1, 6, 6])
    pred = np.array([0, 1, 1, 1, 6, 0])
    # occupied in gt: 4, occupied in pred: 5; both occupied: 4 (class confusion does not matter)
    assert geometric_iou(confusion_matrix(pred, gt)) == pytest.approx(4 / 5)


def test_mask_excludes_voxels():
    gt = np.array([[2, 2], [3, 6]])
    pred = np.array([[2, 3], [3, 3]])
    mask = np.array([[True, False], [True, False]])
    cm = confusion_matrix(pred, gt, mask)
    assert cm.sum() == 2
    assert mean_iou(cm) == pytest.approx(1.0)


def test_class_missing_in_truth_but_predicted_scores_zero():
    gt = np.array([1, 1, 6])
    pred = np.array([1, 4, 6])
    ious = iou_per_class(confusion_matrix(pred, gt))
    assert ious[4] == 0.0
    assert mean_iou(confusion_matrix(pred, gt)) == pytest.approx((0.5 + 0.0) / 2)


def test_all_free_gives_nan_miou():
    gt = np.full(5, FREE)
    cm = confusion_matrix(gt, gt)
    assert math.isnan(mean_iou(cm)) and math.isnan(geometric_iou(cm))


def test_accumulation_over_frames_equals_one_big_frame():
    rng = np.random.default_rng(0)
    gts = [rng.integers(0, 7, (8, 8, 4)) for _ in range(3)]
    preds = [rng.integers(0, 7, (8, 8, 4)) for _ in range(3)]
    masks = [rng.random((8, 8, 4)) < 0.7 for _ in range(3)]
    m = OccupancyMetrics()
    for p, g, k in zip(preds, gts, masks):
        m.update(p, g, k)
    big = confusion_matrix(np.concatenate(preds), np.concatenate(gts), np.concatenate(masks))
    assert np.array_equal(m.cm, big)
    s = m.summary()
    assert s["frames"] == 3 and s["voxels"] == int(sum(k.sum() for k in masks))
    assert s["miou"] == pytest.approx(mean_iou(big), abs=1e-6)
    assert set(s["iou"]) == {"others", "ground", "building", "vegetation", "vehicle", "road"}


def test_summary_reports_none_for_nan():
    m = OccupancyMetrics()
    m.update(np.array([1, 6]), np.array([1, 6]))
    s = m.summary()
    assert s["iou"]["ground"] == 1.0 and s["iou"]["building"] is None


def test_summary_has_the_confusion_matrix_by_name_truth_then_prediction():
    m = OccupancyMetrics()
    # truth building (2) ×3: predicted building, free (6), free; truth free ×2: predicted building both
    m.update(np.array([2, 6, 6, 2, 2]), np.array([2, 2, 2, 6, 6]))
    c = m.summary()["confusion"]
    assert set(c) == set(c["free"]) == {"others", "ground", "building", "vegetation", "vehicle", "road", "free"}
    assert c["building"]["building"] == 1 and c["building"]["free"] == 2 and c["free"]["building"] == 2
    assert sum(sum(row.values()) for row in c.values()) == 5
    assert m.summary()["precision"]["building"] == pytest.approx(1 / 3)


@pytest.mark.parametrize("pred,gt,mask,msg", [
    (np.zeros(3), np.zeros(4), None, "shape"),
    (np.zeros(3), np.zeros(3), np.ones(3), "mask must be bool"),
    (np.array([0, 7, 0]), np.zeros(3), None, "0..6"),
    (np.zeros(3), np.array([-1, 0, 0]), None, "0..6"),
])
def test_bad_inputs_raise_clear_errors(pred, gt, mask, msg):
    with pytest.raises(ValueError, match=msg):
        confusion_matrix(pred, gt, mask)


def test_scene_metrics_pool_their_scenes_and_keep_each_one():
    rng = np.random.default_rng(0)
    frames = [(s, rng.integers(0, 7, (4, 4, 2)), rng.integers(0, 7, (4, 4, 2))) for s in ("b", "a", "b")]
    by_scene, pooled = SceneMetrics(), OccupancyMetrics()
    for scene, pred, gt in frames:
        by_scene.update(scene, pred, gt)
        pooled.update(pred, gt)
    assert by_scene.pooled().summary() == pooled.summary() and by_scene.pooled().frames == 3
    counts = by_scene.confusions()
    assert list(counts) == ["b", "a"]  # in the order first seen
    assert counts["a"] == confusion_matrix(frames[1][1], frames[1][2]).tolist()
    assert counts["b"] == (confusion_matrix(frames[0][1], frames[0][2])
                           + confusion_matrix(frames[2][1], frames[2][2])).tolist()
    assert per_scene_json({"x": counts, "y": {"a": [[1]]}}) == {"b": {"x": counts["b"]},
                                                                "a": {"x": counts["a"], "y": [[1]]}}
    assert SceneMetrics().pooled().summary()["miou"] is None  # nothing seen: no figure, not an error
