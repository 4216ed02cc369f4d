"""`mcop-edge eval --models`: the exported graphs under onnxruntime score what the checkpoint scores
in PyTorch on the same frames, and the two modes refuse each other's flags."""

import json
import subprocess
import sys
from pathlib import Path

from .test_daemon import MODELS

CLI = [sys.executable, "-m", "mcop_edge.service.cli", "eval"]
KEYS = ("single_in_mask_camera", "single_in_mask_swarm", "collaborative_in_mask_swarm")


def test_graphs_score_what_the_checkpoint_scores(val_bench, tmp_path):
    runs = {}
    for mode, source in (("graphs", ["--models", MODELS]), ("torch", ["--checkpoint", str(Path(MODELS) / "model.pt")])):
        out = tmp_path / f"{mode}.json"
        r = subprocess.run(CLI + ["--data", val_bench["out"], *source, "--max-frames", "1", "--json", str(out),
                                  "--quiet"], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        assert "with peers" in r.stdout or "collaborative_in_mask_swarm" in r.stdout
        runs[mode] = json.loads(out.read_text())
    assert runs["graphs"]["frames"] == runs["torch"]["frames"] == 1
    for key in KEYS:
        a, b = runs["graphs"][key]["miou"], runs["torch"][key]["miou"]
        assert abs(a - b) < 1e-3, (key, a, b)
    # both write each scene's matrices, so `compare` pairs a graph evaluation with a checkpoint's
    assert list(runs["graphs"]["per_scene"]) == list(runs["torch"]["per_scene"]) == ["scene_0008"]
    r = subprocess.run([*CLI[:-1], "compare", "--base", str(tmp_path / "torch.json"), "--other",
                        str(tmp_path / "graphs.json"), "--resamples", "20", "--json", str(tmp_path / "pair.json")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "pair.json").read_text())["figures"]
    assert len(rows) == 9 and all(row["difference"] is None or abs(row["difference"]) < 0.1 for row in rows)


def test_modes_refuse_each_others_flags(val_bench):
    for args, message in ((["--models", MODELS, "--checkpoint", "x.pt"], "give --checkpoint"),
                          ([], "give --checkpoint"),
                          (["--models", MODELS, "--threshold", "0.5"], "--threshold applies to --checkpoint only"),
                          (["--models", MODELS, "--every-ego"], "--every-ego applies to --checkpoint only"),
                          (["--checkpoint", "x.pt", "--budget", "500"], "--budget apply to --models only"),
                          (["--models", MODELS, "--drop", "1.5"], "must be a share between 0 and 1")):
        r = subprocess.run(CLI + ["--data", val_bench["out"], *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and message in r.stderr, r.stderr


def test_the_link_conditions_reach_the_blobs(val_bench, tmp_path):
    """A byte budget bounds every blob, int8 blobs carry the scales, a lost answer is not received."""
    def run(*extra):
        out = tmp_path / "e.json"
        r = subprocess.run(CLI + ["--data", val_bench["out"], "--models", MODELS, "--max-frames", "1", "--json",
                                  str(out), "--quiet", *extra], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        return json.loads(out.read_text())

    plain = run()
    assert plain["blob_bytes"]["received"] == 4 * 3 and plain["link"]["value_dtype"] == "fp16"
    trimmed = run("--budget", "300")
    assert trimmed["blob_bytes"]["max"] <= 300 < plain["blob_bytes"]["max"]
    int8 = run("--value-dtype", "int8")
    assert int8["blob_bytes"]["mean"] < plain["blob_bytes"]["mean"]
    lost = run("--drop", "1.0")
    assert lost["blob_bytes"]["received"] == 0
    assert lost["collaborative_in_mask_swarm"]["miou"] == lost["single_in_mask_swarm"]["miou"]
