"""`mcop-edge train` and `mcop-edge eval` as a user runs them, on a generated benchmark."""

import json
import os
import subprocess
import sys
import time

import pytest
import torch

from mcop_edge.models.checkpoint import load_model

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]


def run(*args):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600)


def train_steps(bench, out, steps: int, *flags):
    """`mcop-edge train` of a one-epoch run on the generated benchmark, stopped after `steps`."""
    return run("train", "--data", bench["out"], "--out", str(out), "--max-steps", str(steps), "--epochs", "1",
               *flags, "--quiet")


def test_train_resume_and_eval(tiny_bench, tmp_path):
    out = tmp_path / "run"
    r = train_steps(tiny_bench, out, 2)
    assert r.returncode == 0, r.stderr
    assert "trained 2 steps" in r.stdout and (out / "model.pt").is_file() and (out / "last.pt").is_file()
    model, state = load_model(out / "model.pt")
    assert state["train"]["max_steps"] == 2 and model.cfg.compress == "aar" and model.cfg.aar_straight_through
    r = run("train", "--data", tiny_bench["out"], "--out", str(out), "--max-steps", "2", "--quiet")
    assert r.returncode == 2 and "--resume" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(out), "--max-steps", "3", "--epochs", "1", "--resume",
            "--quiet")
    assert r.returncode == 0 and "trained 3 steps" in r.stdout  # one more step after the two resumed
    r = run("train", "--data", tiny_bench["out"], "--out", str(out), "--max-steps", "4", "--epochs", "1", "--resume",
            "--compress", "avg", "--seed", "3", "--quiet")
    assert r.returncode == 2 and "compress: 'aar' in the run, 'avg' now" in r.stderr and "seed: 0" in r.stderr
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 3  # the refused resume changed nothing
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--threshold", "0.6", "--json", str(tmp_path / "eval.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    figures = json.loads((tmp_path / "eval.json").read_text())
    assert figures["dmpg_threshold"] == 0.6 and figures["cv_bytes"]["transmissions"] == 4 * 3
    assert "collaborative_in_mask_swarm" in r.stdout
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--select", "full", "--json", str(tmp_path / "full.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    full = json.loads((tmp_path / "full.json").read_text())
    assert full["dmpg_mode"] == "full" and full["dmpg_threshold"] == model.cfg.dmpg.threshold
    assert full["cv_bytes"]["mean"] > figures["cv_bytes"]["mean"]  # every cell, not just the requested ones
    r = run("compare", "--base", str(tmp_path / "eval.json"), "--other", str(tmp_path / "full.json"),
            "--resamples", "50", "--json", str(tmp_path / "compare.json"))
    assert r.returncode == 0, r.stderr
    assert "1 scenes, 50 resamples" in r.stdout and "mIoU, with peers, mask_swarm" in r.stdout
    rows = {row["figure"]: row for row in json.loads((tmp_path / "compare.json").read_text())["figures"]}
    peers, alone = rows["mIoU, with peers, mask_swarm"], rows["mIoU, alone, mask_camera"]
    # one scene: every resample is the evaluated figure, and the alone figures do not depend on --select
    assert peers["other"] == pytest.approx(100 * full["collaborative_in_mask_swarm"]["miou"], abs=1e-3)
    assert peers["difference"] == pytest.approx(100 * (full["collaborative_in_mask_swarm"]["miou"]
                                                       - figures["collaborative_in_mask_swarm"]["miou"]), abs=2e-3)
    assert peers["difference_interval"] == [peers["difference"]] * 2
    assert alone["difference"] == 0 and alone["base"] == pytest.approx(100 * figures["single_in_mask_camera"]["miou"],
                                                                      abs=1e-3)
    old = {k: v for k, v in figures.items() if k != "per_scene"}  # an eval JSON from before the matrices
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "bad.json").write_text("{not json")
    for other, message in (("old.json", "no per-scene confusion matrices"), ("bad.json", "is not an eval JSON"),
                           ("missing.json", "cannot read")):
        r = run("compare", "--base", str(tmp_path / "eval.json"), "--other", str(tmp_path / other))
        assert r.returncode == 2 and message in r.stderr, (other, r.stderr)
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--uavs", "2", "--every-ego", "--json", str(tmp_path / "pairs.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    pairs = json.loads((tmp_path / "pairs.json").read_text())
    assert pairs["every_ego"] and pairs["cv_bytes"]["transmissions"] == 4  # four egos, one peer each
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--errors", "--json", str(tmp_path / "errors.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    with_errors = json.loads((tmp_path / "errors.json").read_text())
    errors = with_errors["errors_alone_in_mask_camera"]
    assert "false positives alone in mask_camera" in r.stdout and "building" in r.stdout
    assert "false positives alone in mask_swarm" in r.stdout and "false positives with peers in mask_swarm" in r.stdout
    for key, scored in (("errors_alone_in_mask_swarm", "single_in_mask_swarm"),
                        ("errors_collaborative_in_mask_swarm", "collaborative_in_mask_swarm")):
        for name, e in with_errors[key].items():  # the same predictions in the same mask as the scores
            never = with_errors[scored]["precision"][name] is None
            assert never == all(p is None for p in e["precision_per_height"]), (key, name)
    heights = model.cfg.output_grid.shape[2]
    assert set(errors) == {"others", "ground", "building", "vegetation", "vehicle", "road"}
    assert all(len(e["precision_per_height"]) == heights for e in errors.values())
    for name, e in errors.items():  # a class never predicted has no precision, at any height
        never = with_errors["single_in_mask_camera"]["precision"][name] is None
        assert never == all(p is None for p in e["precision_per_height"]), name
        assert never <= (e["false_positives"] == 0), name
    assert "inside mask_swarm by region" in r.stdout and "peers_unsupported" in r.stdout
    for key, scored in (("regions_alone_in_mask_swarm", "single_in_mask_swarm"),
                        ("regions_collaborative_in_mask_swarm", "collaborative_in_mask_swarm")):
        assert sum(v["voxels"] for v in with_errors[key].values()) == with_errors[scored]["voxels"], key
    assert not [k for k in figures if k.startswith(("errors_", "regions_"))]  # only when asked


@pytest.mark.slow  # three trainings: 40 s on 2 idle AMD EPYC cores
def test_a_stopped_and_resumed_run_ends_with_the_weights_of_an_uninterrupted_one(tiny_bench, tmp_path):
    # ξ 0.65: an untrained model's peers transmit, so the wire's random draws (restored on resume) matter
    common = ("--data", tiny_bench["out"], "--epochs", "3", "--threshold", "0.65", "--quiet")
    r = run("train", "--out", str(tmp_path / "straight"), "--max-steps", "3", *common)
    assert r.returncode == 0, r.stderr
    r = run("train", "--out", str(tmp_path / "stopped"), "--max-steps", "2", *common)
    assert r.returncode == 0, r.stderr
    at_two = torch.load(tmp_path / "stopped" / "model.pt", weights_only=True)["model"]
    r = run("train", "--out", str(tmp_path / "stopped"), "--max-steps", "3", "--resume", *common)
    assert r.returncode == 0 and "trained 3 steps" in r.stdout, r.stderr
    straight = torch.load(tmp_path / "straight" / "model.pt", weights_only=True)["model"]
    resumed = torch.load(tmp_path / "stopped" / "model.pt", weights_only=True)["model"]
    assert straight.keys() == resumed.keys()
    for k in straight:
        assert torch.equal(straight[k], resumed[k]), k
    assert any(not torch.equal(straight[k], at_two[k]) for k in straight)  # the third step did move the weights


@pytest.mark.slow  # a training killed and resumed: 47 s on 2 idle AMD EPYC cores
def test_a_run_killed_mid_epoch_resumes_from_its_last_save_every_checkpoint(tiny_bench, tmp_path):
    # a long schedule (the run is killed long before its end); last.pt every 3 steps, not only at epoch ends
    common = ("--data", tiny_bench["out"], "--epochs", "50", "--threshold", "0.65", "--quiet")
    killed = tmp_path / "killed"
    proc = subprocess.Popen([*CLI, "train", "--out", str(killed), "--save-every", "3", *common],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 300
        while not (killed / "last.pt").is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        proc.kill()
        _, err = proc.communicate()
    assert (killed / "last.pt").is_file(), err.decode()[-2000:]
    saved = torch.load(killed / "last.pt", weights_only=True)
    step = saved["step"]
    assert step > 0 and step % 3 == 0 and not (killed / "model.pt").exists()
    r = run("train", "--out", str(killed), "--max-steps", str(step + 1), "--resume", *common)
    assert r.returncode == 0 and f"trained {step + 1} steps" in r.stdout, r.stderr
    r = run("train", "--out", str(tmp_path / "straight"), "--max-steps", str(step + 1), *common)
    assert r.returncode == 0, r.stderr
    straight = torch.load(tmp_path / "straight" / "model.pt", weights_only=True)["model"]
    resumed = torch.load(killed / "model.pt", weights_only=True)["model"]
    for k in straight:
        assert torch.equal(straight[k], resumed[k]), k


def test_the_depth_and_image_class_weights_reach_the_total_loss(tiny_bench, tmp_path):
    out = tmp_path / "weights"
    r = train_steps(tiny_bench, out, 1, "--depth-bins", "8", "--image-classes", "on", "--depth-weight", "0.25",
                    "--image-class-weight", "2", "--image-lovasz", "0.5")
    assert r.returncode == 0, r.stderr
    row = json.loads((out / "log.jsonl").read_text().splitlines()[-1])
    # LossConfig's other weights: communication 0.01, occupancy 1, perception 0.5; rows are rounded to 5 places
    expected = row["seg"] + 0.01 * row["com"] + row["occupancy"] + 0.5 * row["perception"] + \
        0.25 * row["depth"] + 2.0 * row["image_class"] + 0.5 * row["image_lovasz"]
    assert abs(row["loss"] - expected) < 1e-4 and row["depth"] > 0.1 and 0 < row["image_lovasz"] <= 1
    assert json.loads((out / "train.json").read_text())["train"]["depth_weight"] == 0.25
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "8", "--image-classes", "on", "--image-class-weight", "2",
                    "--image-lovasz", "0.5", "--resume")
    assert r.returncode == 2 and "depth_weight: 0.25 in the run, 1.0 now" in r.stderr


@pytest.mark.slow  # a lever not in the bundle: 14 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_the_depth_head_as_a_target_only(tiny_bench, tmp_path):
    out = tmp_path / "depth-aux"
    r = train_steps(tiny_bench, out, 1, "--depth-bins", "8", "--depth-attention", "off")
    assert r.returncode == 0, r.stderr
    model, _ = load_model(out / "model.pt")
    assert model.cfg.depth_bins == 8 and not model.cfg.depth_attention
    row = json.loads((out / "log.jsonl").read_text().splitlines()[-1])
    assert row["depth"] > 0.1 and "depth_sharpness" not in row
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "8", "--resume")  # attention on: another model
    assert r.returncode == 2 and "depth_attention" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-attention", "maybe")
    assert r.returncode == 2 and "--depth-attention" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-attention", "off")
    assert r.returncode == 2 and "pass --depth-bins N with it" in r.stderr and not (tmp_path / "x").exists()


@pytest.mark.slow  # a lever not in the bundle: 22 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_the_ground_plane_prior(tiny_bench, tmp_path):
    """--depth-prior on: the depth head reads the ground plane; --ground-gate on: the gate takes it on ground
    pixels (what they change: test_depth.py). They need --depth-bins (and the gate, --image-classes), and a
    resumed run cannot drop them."""
    out = tmp_path / "prior"
    r = train_steps(tiny_bench, out, 1, "--depth-bins", "8", "--depth-prior", "on")
    assert r.returncode == 0, r.stderr
    model, _ = load_model(out / "model.pt")
    assert model.cfg.depth_prior and model.depth.net[0].in_channels == model.cfg.embed_dims + 9
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "8", "--resume")
    assert r.returncode == 2 and "depth_prior" in r.stderr
    r = train_steps(tiny_bench, tmp_path / "gate", 1, "--depth-bins", "8", "--image-classes", "on",
                    "--ground-gate", "on")
    assert r.returncode == 0, r.stderr
    assert load_model(tmp_path / "gate" / "model.pt")[0].cfg.ground_gate
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-prior", "on")
    assert r.returncode == 2 and "--depth-prior on is an input of the depth head" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--ground-gate", "on", "--depth-bins",
            "8")  # each condition of MCOPConfig's own check: test_depth.py
    assert r.returncode == 2 and "pass --depth-bins N and --image-classes on with it" in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # a lever not in the bundle: 17 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_the_depth_head_binned_by_height(tiny_bench, tmp_path):
    """--depth-space height: the depth head's bins are the surface's height (what it changes: test_depth.py);
    it needs --depth-bins, does not take the ground plane, and a resumed run cannot change it."""
    out = tmp_path / "height"
    r = train_steps(tiny_bench, out, 1, "--depth-bins", "16", "--depth-space", "height")
    assert r.returncode == 0, r.stderr
    model, _ = load_model(out / "model.pt")
    assert model.cfg.depth_space == "height" and model.cfg.depth_range == 25.6
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "16", "--resume")
    assert r.returncode == 2 and "depth_space" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-space", "height")
    assert r.returncode == 2 and "pass --depth-bins N with it" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-space", "height",
            "--depth-bins", "16", "--depth-prior", "on")
    assert r.returncode == 2 and "does not take --depth-prior or --ground-gate" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-space", "disparity")
    assert r.returncode == 2 and "--depth-space" in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # a lever not in the bundle: 39 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_and_eval_with_the_depth_oracle(tiny_bench, tmp_path):
    """--depth-oracle on: the labels' first-hit depth gates the attention in training and in eval; both refuse
    it without the depth gate, and resume refuses a change."""
    out = tmp_path / "oracle"
    r = train_steps(tiny_bench, out, 1, "--depth-bins", "8", "--depth-oracle", "on")
    assert r.returncode == 0, r.stderr
    _, state = load_model(out / "model.pt")
    assert state["train"]["depth_oracle"] is True
    for flags in ((), ("--depth-oracle",)):  # what the oracle changes in eval: test_depth.py
        js = tmp_path / f"eval{len(flags)}.json"
        r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
                "--max-frames", "1", "--quiet", "--json", str(js), *flags)
        assert r.returncode == 0, r.stderr
        assert json.loads(js.read_text())["depth_oracle"] is bool(flags)
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "8", "--resume")
    assert r.returncode == 2 and "depth_oracle: True in the run, False now" in r.stderr
    for flags in (("--depth-oracle", "on"), ("--depth-bins", "8", "--depth-attention", "off", "--depth-oracle", "on")):
        r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), *flags)
        assert r.returncode == 2 and "--depth-oracle gates the depth-aware attention" in r.stderr
    assert not (tmp_path / "x").exists()
    plain = tmp_path / "plain"
    assert train_steps(tiny_bench, plain, 1).returncode == 0
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(plain / "model.pt"), "--split", "train",
            "--max-frames", "1", "--depth-oracle", "--quiet")
    assert r.returncode == 2 and "has none" in r.stderr
    r = run("eval", "--data", tiny_bench["out"], "--models", str(tmp_path), "--depth-oracle")
    assert r.returncode == 2 and "--depth-oracle applies to --checkpoint only" in r.stderr


def test_train_with_full_selection_keeps_the_mode_in_the_checkpoint(tiny_bench, tmp_path):
    out = tmp_path / "full"
    r = train_steps(tiny_bench, out, 1, "--select", "full")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert model.cfg.dmpg.mode == "full" and state["train"]["select"] == "full"


@pytest.mark.slow  # 58 s where bfloat16 is emulated (no AVX512-BF16 or AMX)
def test_train_with_depth_lovasz_and_bfloat16_then_eval(tiny_bench, tmp_path):
    out = tmp_path / "depth"
    r = train_steps(tiny_bench, out, 2, "--depth-bins", "8", "--image-classes", "on", "--lovasz", "0.5", "--amp", "on",
                    "--affinity", "0.25")
    assert r.returncode == 0, r.stderr
    # the warning says so exactly where autocast would be emulated (this CPU's own oneDNN check)
    assert ("no native bfloat16" in r.stderr) == (not torch.ops.mkldnn._is_mkldnn_bf16_supported())
    model, state = load_model(out / "model.pt")
    assert model.cfg.depth_bins == 8 and model.cfg.image_classes
    assert state["train"]["lovasz"] == 0.5 and state["train"]["amp"] is True and state["train"]["affinity"] == 0.25
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert rows[-1]["depth"] > 0 and rows[-1]["lovasz"] > 0 and rows[-1]["image_class"] > 0 and rows[-1]["affinity"] > 0
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    r = train_steps(tiny_bench, out, 3, "--depth-bins", "8", "--image-classes", "on", "--lovasz", "0.5",
                    "--affinity", "0.25", "--resume")  # no --amp on
    assert r.returncode == 2 and "amp: True in the run, False now" in r.stderr


@pytest.mark.slow  # a lever not in the bundle: 17 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_a_finer_query_grid(tiny_bench, tmp_path):
    out = tmp_path / "fine"
    r = train_steps(tiny_bench, out, 1, "--query-downsample", "2,2,2")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert model.cfg.query_downsample == (2, 2, 2) and model.cfg.query_grid.shape == (32, 32, 8)
    assert tuple(state["train"]["query_downsample"]) == (2, 2, 2)
    r = train_steps(tiny_bench, out, 2, "--resume")  # the preset's grid is another model
    assert r.returncode == 2 and "query_downsample: (2, 2, 2) in the run, (2, 2, 4) now" in r.stderr


def test_train_with_another_image_size(tiny_bench, tmp_path):
    out = tmp_path / "large"
    r = train_steps(tiny_bench, out, 1, "--image-size", "320,160", "--image-classes", "on")
    assert r.returncode == 0, r.stderr  # the 256 × 128 frames are resized to cover 320 × 160
    model, state = load_model(out / "model.pt")
    assert model.cfg.image_size == (320, 160) and tuple(state["train"]["image_size"]) == (320, 160)
    r = train_steps(tiny_bench, out, 2, "--image-classes", "on", "--resume")  # the preset's size is another model
    assert r.returncode == 2 and "image_size: (320, 160) in the run, (256, 128) now" in r.stderr
    r = train_steps(tiny_bench, out, 1, "--image-size", "16,16")
    assert r.returncode == 2 and "must be two whole numbers of 32 or more, W,H, got '16,16'" in r.stderr


def test_train_with_a_wider_backbone(tiny_bench, tmp_path):
    out = tmp_path / "wide"
    r = train_steps(tiny_bench, out, 1, "--backbone-width", "24")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert model.cfg.backbone_width == 24 and model.backbone.out_channels[-1] == 8 * 24
    assert state["train"]["backbone_width"] == 24
    r = train_steps(tiny_bench, out, 2, "--resume")  # the preset's width is another model
    assert r.returncode == 2 and "backbone_width: 24 in the run, 16 now" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--backbone-width", "0")
    assert r.returncode == 2 and "--backbone-width" in r.stderr


def _trained_with(bench, tmp_path, flag: str, field: str):
    """Two steps with `flag on`: the checkpoint says so, a resume without it is another model, and a
    bad value is refused. Returns the run folder and its model."""
    out = tmp_path / field
    r = train_steps(bench, out, 2, flag, "on")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert getattr(model.cfg, field) and state["train"][field]
    r = train_steps(bench, out, 3, "--resume")  # without it, another model
    assert r.returncode == 2 and f"{field}: True in the run, False now" in r.stderr
    r = run("train", "--data", bench["out"], "--out", str(tmp_path / "x"), flag, "yes please")
    assert r.returncode == 2 and flag in r.stderr
    return out, model


def test_train_with_ray_depth_learns_the_mix(tiny_bench, tmp_path):
    _, model = _trained_with(tiny_bench, tmp_path, "--ray-depth", "ray_depth")
    assert all(float(layer.image_attn.ray.out.weight.detach().abs().max()) > 0 for layer in model.safe.layers)


@pytest.mark.slow  # a lever not in the bundle: 22 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_line_of_sight_learns_it_and_export_says_it_cannot_carry_it(tiny_bench, tmp_path):
    out, model = _trained_with(tiny_bench, tmp_path, "--line-of-sight", "line_of_sight")
    assert float(model.los.out.weight.detach().abs().max()) > 0  # it starts at zero: trained
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(out / "model.pt"), "--split", "train",
            "--max-frames", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    r = run("export", "--checkpoint", str(out / "model.pt"), "--out", str(tmp_path / "graphs"))
    assert r.returncode == 2 and "--line-of-sight on" in r.stderr and not (tmp_path / "graphs").exists()


def test_train_and_eval_reject_bad_input(tiny_bench, tmp_path):
    r = run("train", "--data", str(tmp_path), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "no index.json" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--compress", "zip")
    assert r.returncode == 2 and "invalid choice: 'zip'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--threshold", "1.5")
    assert r.returncode == 2 and "between 0 and 1" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--aar-straight-through", "yes")
    assert r.returncode == 2 and "must be 'on' or 'off', got 'yes'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--lovasz", "-1")
    assert r.returncode == 2 and "must be a weight of 0 or more, got '-1'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--affinity", "-0.5")
    assert r.returncode == 2 and "must be a weight of 0 or more, got '-0.5'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-weight", "nan")
    assert r.returncode == 2 and "must be a weight of 0 or more, got 'nan'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--save-every", "-1")
    assert r.returncode == 2 and "--save-every" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--depth-bins", "-3")
    assert r.returncode == 2 and "--depth-bins" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--query-downsample", "2,2")
    assert r.returncode == 2 and "three whole numbers of 1 or more, X,Y,Z, got '2,2'" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--query-downsample", "3,2,2")
    assert r.returncode == 2 and "not divisible by query_downsample (3, 2, 2)" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--image-lovasz", "0.5")
    assert r.returncode == 2 and "pass --image-classes on with it" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--select", "some")
    assert r.returncode == 2 and "invalid choice: 'some'" in r.stderr
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(tmp_path / "none.pt"))
    assert r.returncode == 2 and "not found" in r.stderr
    r = run("eval", "--data", tiny_bench["out"], "--checkpoint", str(tmp_path / "none.pt"), "--split", "val")
    assert r.returncode == 2
    r = run("eval", "--data", tiny_bench["out"], "--models", str(tmp_path), "--errors")
    assert r.returncode == 2 and "--errors applies to --checkpoint only" in r.stderr


@pytest.mark.slow
def test_torchrun_two_processes_train_with_distributed_data_parallel(tiny_bench, tmp_path):
    """DistributedDataParallel on CPU (gloo): two ranks, each on its half of the frames."""
    out = tmp_path / "ddp"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                        "29517", "-m", "mcop_edge.service.cli", "train", "--data", tiny_bench["out"], "--out", str(out),
                        "--max-steps", "1", "--epochs", "1", "--quiet"], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((out / "train.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 1


@pytest.mark.slow  # a lever not in the bundle: 11 s of training and checks on 2 AMD EPYC cores (a slow hour)
def test_train_with_first_stride_4_keeps_it_and_the_image_heads_on_stride_8(tiny_bench, tmp_path):
    out = tmp_path / "fine"
    r = train_steps(tiny_bench, out, 2, "--first-stride", "4", "--image-classes", "on")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert model.cfg.first_stride == 4 and state["train"]["first_stride"] == 4
    assert len(model.fpn.lateral) == 4 and len(model.fpn.output) == 3  # stride 32 enters the top-down sum only
    r = train_steps(tiny_bench, out, 3, "--image-classes", "on", "--resume")  # without it, another model
    assert r.returncode == 2 and "first_stride: 4 in the run, 8 now" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--first-stride", "16")
    assert r.returncode == 2 and "--first-stride" in r.stderr


def test_train_with_a_relu_head_keeps_it_in_the_checkpoint(tiny_bench, tmp_path):
    out = tmp_path / "relu"
    r = train_steps(tiny_bench, out, 1, "--head-activation", "relu")
    assert r.returncode == 0, r.stderr
    model, state = load_model(out / "model.pt")
    assert model.cfg.head_activation == "relu" and state["train"]["head_activation"] == "relu"
    assert isinstance(model.head.mlp[1], torch.nn.ReLU)
    r = train_steps(tiny_bench, out, 2, "--resume")  # without it, the softplus head: another model
    assert r.returncode == 2 and "head_activation: 'relu' in the run, 'softplus' now" in r.stderr
    r = run("train", "--data", tiny_bench["out"], "--out", str(tmp_path / "x"), "--head-activation", "tanh")
    assert r.returncode == 2 and "--head-activation" in r.stderr


@pytest.mark.slow  # 30–50 s of training; load_init itself is tested fast (test_decoder_refine.py)
def test_train_from_a_checkpoint_with_init_and_with_height_weights(tiny_bench, tmp_path):
    first = tmp_path / "first"
    assert train_steps(tiny_bench, first, 1, "--seed", "3").returncode == 0
    start, _ = load_model(first / "model.pt")
    # another seed's initialisation, a rate too small to move the weights: the fine-tune ends where it began
    tuned = tmp_path / "tuned"
    r = train_steps(tiny_bench, tuned, 1, "--init", str(first / "model.pt"), "--lr", "1e-12", "--height-weights", "on")
    assert r.returncode == 0, r.stderr
    end, state = load_model(tuned / "model.pt")
    for (name, a), (_, b) in zip(start.named_parameters(), end.named_parameters()):
        assert torch.allclose(a, b, atol=1e-6), name
    assert state["train"]["init"] == str(first / "model.pt") and state["train"]["height_weights"]
    summary = json.loads((tuned / "train.json").read_text())
    heights = summary["height_weight"]
    assert len(heights) == 7 and {len(row) for row in heights} == {start.cfg.output_grid.shape[2]}
    assert heights[1] == [1.0] * len(heights[1])  # ground lies in one level: nothing to move
    assert json.loads((first / "train.json").read_text())["height_weight"] is None
    r = train_steps(tiny_bench, tuned, 2, "--init", str(first / "model.pt"), "--lr", "1e-12", "--resume")
    assert r.returncode == 2 and "height_weights: True in the run, False now" in r.stderr
    # the head's activation has no weights: a fine-tune may change it, and starts from the same weights; it
    # may add the decoder's refine block, which starts as the identity (tests/network/test_decoder_refine.py)
    silu = tmp_path / "silu"
    r = train_steps(tiny_bench, silu, 1, "--init", str(first / "model.pt"), "--lr", "1e-12",
                    "--head-activation", "silu", "--decoder-refine", "on")
    assert r.returncode == 0, r.stderr
    end, _ = load_model(silu / "model.pt")
    assert end.cfg.head_activation == "silu" and isinstance(end.head.mlp[1], torch.nn.SiLU)
    assert end.cfg.decoder_refine and end.cafi.refine is not None
    tuned_weights = dict(end.named_parameters())
    for name, a in start.named_parameters():
        assert torch.allclose(a, tuned_weights.pop(name), atol=1e-6), name
    assert tuned_weights and all(k.startswith("cafi.refine.") for k in tuned_weights)
    # another network than the checkpoint's, or no checkpoint: refused before a run folder is made
    r = train_steps(tiny_bench, tmp_path / "other", 1, "--init", str(first / "model.pt"), "--compress", "avg")
    assert r.returncode == 2 and "holds another network" in r.stderr and "compress: 'aar' in" in r.stderr
    r = train_steps(tiny_bench, tmp_path / "none", 1, "--init", str(tmp_path / "missing.pt"))
    assert r.returncode == 2 and "not found" in r.stderr
    assert not (tmp_path / "other").exists() and not (tmp_path / "none").exists()
