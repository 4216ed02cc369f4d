"""Per-class logit offsets (`mcop-edge calibrate`): the fit by hand, folded into the head, end to end."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mcop_edge.models.calibrate import Voxels, apply_offsets, fit_offsets, miou_moving, miou_with, objective, rival
from mcop_edge.models.checkpoint import load_model
from mcop_edge.models.data.source import spread
from mcop_edge.models.network.config import network_config
from mcop_edge.models.network.mcop import MCOP
from mcop_edge.runtime.classes import FREE, NUM_CLASSES

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]
BUNDLED = Path(__file__).resolve().parents[2] / "models" / "zoo" / "tiny" / "model.pt"
BUILDING = 2


def two_building_four_free() -> Voxels:
    """Every voxel leans to building (logit 1); the free ones also have free at 0.5, the buildings 0."""
    logits = np.zeros((6, NUM_CLASSES), np.float32)
    logits[:, BUILDING] = 1.0
    logits[2:, FREE] = 0.5
    return Voxels(logits, np.array([BUILDING] * 2 + [FREE] * 4, np.uint8))


def test_an_offset_moves_the_boundary_by_hand():
    v = two_building_four_free()
    zero = np.zeros(NUM_CLASSES)
    # all six predicted building: IoU 2 / 6, the only class present
    assert miou_with(v, zero) == pytest.approx(1 / 3)
    shift = zero.copy()
    shift[BUILDING] = -0.75  # buildings 0.25 > 0, free voxels 0.25 < 0.5
    assert miou_with(v, shift) == pytest.approx(1.0)
    shift[BUILDING] = -1.5  # nothing is building any more
    assert miou_with(v, shift) == pytest.approx(0.0)


def test_the_fit_finds_the_offset_and_never_loses():
    v = two_building_four_free()
    offsets, best = fit_offsets([v])
    assert best == pytest.approx(1.0) and offsets[FREE] == 0.0
    assert -1.0 < offsets[BUILDING] < -0.5  # at -1 every class ties on the buildings and 'others' (id 0) wins
    # logits that know the label (+2) with noise, and lean +1.5 towards building: the fit takes the lean back
    rng = np.random.default_rng(0)
    labels = rng.integers(0, NUM_CLASSES, 20000)
    logits = 2.0 * np.eye(NUM_CLASSES)[labels] + rng.normal(size=(20000, NUM_CLASSES))
    logits[:, BUILDING] += 1.5
    noisy = Voxels(logits.astype(np.float32), labels.astype(np.uint8))
    offsets, best = fit_offsets([noisy])
    assert best > objective([noisy], np.zeros(NUM_CLASSES)) + 0.05 and offsets[FREE] == 0.0
    assert -2.0 <= offsets[BUILDING] <= -1.0
    assert np.all(np.abs(np.delete(offsets, BUILDING)) <= 0.5)


def tied_voxels(seed: int, n: int = 3000) -> Voxels:
    """Whole-number logits in 0..3, so that many voxels tie between classes, and labels that follow them."""
    rng = np.random.default_rng(seed)
    logits = rng.integers(0, 4, (n, NUM_CLASSES)).astype(np.float32)
    labels = np.where(rng.random(n) < 0.6, logits.argmax(1), rng.integers(0, NUM_CLASSES, n))
    return Voxels(logits, labels.astype(np.uint8))


def test_moving_one_class_scores_as_the_full_argmax_ties_included():
    v = tied_voxels(1)
    offsets = np.array([0.0, 0.5, -1.0, 0.0, 1.0, -0.5, 0.25])
    for c in range(NUM_CLASSES):
        r = rival(v, offsets, c)
        for shift in (-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0):
            moved = offsets.copy()
            moved[c] += shift
            assert miou_moving(r, c, moved[c]) == miou_with(v, moved), (c, shift)


def fit_by_argmax(sets: list[Voxels]) -> tuple[np.ndarray, float]:
    """The coordinate ascent written out on the full argmax: what fit_offsets must reproduce exactly."""
    offsets = np.zeros(NUM_CLASSES)
    best = objective(sets, offsets)
    for step in (1.0, 0.5, 0.25):
        improved = True
        while improved:
            improved = False
            for c in [c for c in range(NUM_CLASSES) if c != FREE]:
                for k in (-4, -3, -2, -1, 1, 2, 3, 4):
                    trial = offsets.copy()
                    trial[c] += k * step
                    if (score := objective(sets, trial)) > best + 1e-9:
                        offsets, best, improved = trial, score, True
    return offsets, best


def test_the_fit_takes_the_same_steps_as_the_full_argmax():
    sets = [tied_voxels(2), tied_voxels(3, 2000)]
    for v in sets:
        v.logits[:, BUILDING] += 1.0  # a lean for the fit to take back, ties kept (whole numbers)
    fast, fast_best = fit_offsets(sets)
    slow, slow_best = fit_by_argmax(sets)
    assert np.array_equal(fast, slow) and fast_best == slow_best and np.any(fast != 0)


def test_offsets_fold_into_the_head_bias_exactly():
    torch.manual_seed(0)
    model = MCOP(network_config("tiny")).eval()
    x = torch.randn(1, model.cafi.out_channels, 4, 8, 8)
    offsets = np.arange(NUM_CLASSES, dtype=np.float64) - 3.0
    with torch.no_grad():
        before = model.head(x)
        apply_offsets(model, offsets)
        after = model.head(x)
    assert torch.allclose(after - before, torch.tensor(offsets, dtype=torch.float32).view(1, -1, 1, 1, 1), atol=1e-5)


def run(*args):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600)


def test_calibrate_writes_a_checkpoint_that_eval_scores_as_fitted(tiny_bench, tmp_path):
    out, report = tmp_path / "calibrated.pt", tmp_path / "calibration.json"
    r = run("calibrate", "--checkpoint", str(BUNDLED), "--data", tiny_bench["out"], "--split", "train",
            "--max-frames", "1", "--out", str(out), "--json", str(report), "--quiet")
    assert r.returncode == 0, r.stderr
    rep = json.loads(report.read_text())
    assert rep["offsets"]["free"] == 0.0 and "wrote" in r.stdout
    before, after = rep["miou_before"], rep["miou_after"]
    assert (after["alone"] + after["together"]) >= (before["alone"] + before["together"])
    base, _ = load_model(BUNDLED)
    calibrated, state = load_model(out)
    old, new = base.state_dict(), calibrated.state_dict()
    changed = [k for k in old if not torch.equal(old[k], new[k])]
    assert changed in ([], ["head.mlp.2.bias"])
    delta = (new["head.mlp.2.bias"] - old["head.mlp.2.bias"]).numpy()
    assert np.allclose(delta, list(rep["offsets"].values()), atol=1e-3)
    assert state["calibration"]["frames"] == 1 and state["calibration"]["scenes"] == 1
    assert state["train"] == torch.load(BUNDLED, weights_only=True)["train"]
    # eval of the written checkpoint on the same frames gives the figures the fit reported
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out), "--split", "train", "--max-frames", "1",
            "--json", str(tmp_path / "eval.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert 100 * ev["single_in_mask_camera"]["miou"] == pytest.approx(after["alone"], abs=2e-3)
    assert 100 * ev["collaborative_in_mask_swarm"]["miou"] == pytest.approx(after["together"], abs=2e-3)


def test_the_frames_are_spread_over_the_scenes():
    keys = [(f"scene_{s:04d}", f) for s in range(4) for f in range(10)]  # a split's keys, scene by scene
    assert spread(keys, 4) == [("scene_0000", 0), ("scene_0001", 3), ("scene_0002", 6), ("scene_0003", 9)]
    assert len({scene for scene, _ in spread(keys, 8)}) == 4 and spread(keys, 1) == [keys[0]]
    assert spread(keys, None) == keys and spread(keys, 99) == keys


def test_calibrate_rejects_bad_input(tiny_bench, tmp_path):
    r = run("calibrate", "--checkpoint", str(BUNDLED), "--data", tiny_bench["out"], "--out", str(BUNDLED))
    assert r.returncode == 2 and "is the input checkpoint" in r.stderr
    r = run("calibrate", "--checkpoint", str(tmp_path / "none.pt"), "--data", tiny_bench["out"],
            "--out", str(tmp_path / "c.pt"))
    assert r.returncode == 2 and "not found" in r.stderr
    r = run("calibrate", "--checkpoint", str(BUNDLED), "--data", tiny_bench["out"], "--out", str(tmp_path / "c.pt"),
            "--max-frames", "0")
    assert r.returncode == 2 and "--max-frames" in r.stderr
    r = run("calibrate", "--checkpoint", str(BUNDLED), "--data", str(tmp_path), "--out", str(tmp_path / "c.pt"))
    assert r.returncode == 2 and not (tmp_path / "c.pt").exists()
