"""`python -m mcop_edge.models.ablations` end to end on a generated benchmark: two variants, one
seed, two steps each; the tables and plots it writes, and its answers to bad input."""

import dataclasses
import json
import subprocess
import sys

import pytest

from mcop_edge.models.ablations import mean_spread


def test_mean_and_spread_over_seeds():
    assert mean_spread([20.0, 23.0]) == {"mean": 21.5, "spread": 1.5, "values": [20.0, 23.0]}


@pytest.mark.slow  # two short trainings and twelve settings scored: 50 s alone on 2 cores, 105 s beside a training
def test_ablations_train_score_tabulate_and_plot(val_bench, tmp_path):
    like = tmp_path / "like"
    like.mkdir()
    (like / "train.json").write_text(json.dumps({"train": {"depth_bins": 4, "wire": False, "data": "ignored",
                                                           "seed": 9, "unknown_field": 1}}))
    out, figures = tmp_path / "abl", tmp_path / "fig"
    cmd = [sys.executable, "-m", "mcop_edge.models.ablations", "--data", val_bench["out"], "--out", str(out),
           "--like", str(like), "--seeds", "0", "--variants", "aar", "full", "--max-steps", "2",
           "--max-frames", "1", "--figures", str(figures)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "| aar |" in r.stdout and "| dmpg xi=0.6 |" in r.stdout and "| full (trained and run so) |" in r.stdout
    assert "| 512 B |" in r.stdout and "UAVs in the swarm | 1 | 2 | 3 | 4 |" in r.stdout
    saved = json.loads((out / "ablations.json").read_text())
    trained = json.loads((out / "aar-s0" / "train.json").read_text())["train"]
    assert trained["depth_bins"] == 4 and trained["wire"] is False and trained["seed"] == 0  # --like, but own seed
    assert json.loads((out / "full-s0" / "train.json").read_text())["train"]["select"] == "full"
    budget = saved["summary"]["budget"]
    assert budget["256"]["bytes"]["mean"] <= 256 and budget["2048"]["bytes"]["mean"] <= 2048
    assert sorted(p.name for p in figures.iterdir()) == ["ablation_budget.png", "ablation_selection.png",
                                                         "ablation_uav_count.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in figures.iterdir())
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=900)  # everything cached: nothing retrained
    assert r2.returncode == 0 and r2.stdout == r.stdout
    bad = subprocess.run([*cmd[:7], "--like", str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no train.json" in bad.stderr


def test_cached_scores_count_only_for_the_same_settings():
    from mcop_edge.models.ablations import scored_as, settings_for
    from mcop_edge.models.evaluate import Setting

    settings = settings_for("aar")
    assert [s for s in settings if s.uavs] == [Setting("uavs2", uavs=2, every_ego=True),
                                               Setting("uavs3", uavs=3, every_ego=True)]
    saved = {s.name: {"setting": dataclasses.asdict(s)} for s in settings}
    assert scored_as(saved, settings)
    del saved["alone"]["setting"]["every_ego"]  # a cache from before the field: its default, the same setting
    assert scored_as(saved, settings)
    saved["uavs2"]["setting"]["every_ego"] = False  # scored the first two UAVs only: stale
    assert not scored_as(saved, settings)
    assert not scored_as({s.name: {"setting": dataclasses.asdict(s)} for s in settings[:-1]}, settings)
