"""`mcop-edge profile`: a profile of the bundled model finishes with every field of its report,
percentiles are ordered, FLOPs agree with PyTorch's counter, the load mode stops at its bounds
against a real daemon, and bad folders, providers and URLs get clear errors."""

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from mcop_edge.runtime.ort_profile import matmul_model, node_flops, read_records, summarise
from mcop_edge.runtime.stats import summary
from mcop_edge.service.load import LoadConfig, LoadError, run_load
from mcop_edge.service.profile import STAGES, ProfileConfig
from mcop_edge.service.profile_input import benchmark_input

from .test_daemon import MODELS, free_port, start_daemon, stop

CLI = [sys.executable, "-m", "mcop_edge.service.cli", "profile"]
PERCENTILE_KEYS = ("n", "min", "p50", "p90", "p95", "p99", "max", "mean", "std")


def _ordered(s: dict) -> bool:
    return s["min"] <= s["p50"] <= s["p90"] <= s["p95"] <= s["p99"] <= s["max"] and s["min"] <= s["mean"] <= s["max"]


def test_summary_percentiles_are_ordered():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 100):
        s = summary(rng.exponential(10.0, n))
        assert set(s) == set(PERCENTILE_KEYS) and s["n"] == n and _ordered(s)
    assert summary([])["n"] == 0
    assert summary([3.0])["std"] == 0.0


def test_profile_of_the_bundled_model_reports_every_field(val_bench, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(MODELS, copy, ignore=shutil.ignore_patterns("model.pt", "sweep", "log.jsonl"))
    out, trace = tmp_path / "p.json", tmp_path / "trace.json"
    r = subprocess.run(CLI + ["--models", MODELS, str(copy), "--runs", "3", "--warmup", "1", "--op-runs", "2",
                              "--top", "10", "--threads", "2", "--data", val_bench["out"], "--json", str(out),
                              "--trace", str(trace), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "p50 ms" in r.stdout and "end to end" in r.stdout and "top operators" in r.stdout
    report = json.loads(out.read_text())
    for key in ("source", "peers", "runs", "threads", "thread_pool", "matmul_gflops", "peak_rss_mib", "models"):
        assert key in report
    assert report["peers"] == 3 and report["threads"] == 2 and report["matmul_gflops"] > 1
    assert len(report["models"]) == 2
    for m in report["models"]:
        assert m["providers"][0] == "CPUExecutionProvider" and m["cold_start_s"] > 0
        for stage in (*STAGES, "graphs", "end_to_end"):
            s = m["stages_ms"][stage]
            assert set(s) == set(PERCENTILE_KEYS) and s["n"] == 3 and _ordered(s), stage
        assert m["stages_ms"]["end_to_end"]["min"] >= m["stages_ms"]["graphs"]["min"]
        for g in ("encoder", "mask", "fusion"):
            x = m["graphs"][g]
            assert x["dense_gflop"] > 0 and x["floor_ms"] > 0 and x["p50_over_floor"] > 1
            shares = sum(o["share"] for o in x["top_ops"])
            assert x["top_ops"] and 0.99 < shares <= 1.0 + 1e-9 or len(x["top_ops"]) == 10
            assert len(x["top_nodes"]) == 10 and x["cold_start_s"] >= 0  # --top sets the nodes listed too
        t = m["bytes_per_transmission"]
        assert len(t["fp16"]["per_peer"]) == 3 and t["int8"]["mean"] <= t["fp16"]["mean"]
        assert m["rss_after_load_mib"] > 0 and 0 <= m["overhead_share_p50"] < 1
    assert report["models"][0]["fingerprint"] == report["models"][1]["fingerprint"]
    events = json.loads(trace.read_text())["traceEvents"]
    names = {e["args"]["name"] for e in events if e.get("ph") == "M"}
    assert {"mcop-edge stages", "onnxruntime encoder", "onnxruntime fusion"} <= names
    assert any(e.get("name") == "encoder" and e.get("cat") == "stage" for e in events)
    assert any(e.get("args", {}).get("op_name") == "GridSample" for e in events)


def test_synthetic_frame_needs_no_benchmark(tmp_path):
    from mcop_edge.service.profile import run_profile

    # per-session pools: a shared pool would bind every later session of this test process
    r = run_profile(ProfileConfig(models=(MODELS,), runs=2, warmup=0, op_runs=1, peers=1, threads=2,
                                  thread_pool="per_session"), progress=False)
    assert r["source"].startswith("synthetic") and r["models"][0]["stages_ms"]["encoder"]["n"] == 2
    assert r["thread_pool"] == "per_session"


def test_defaults_need_no_flags_but_a_bounded_run():
    """Default threads (0) with the shared pool, a synthetic frame, no peers, png responses."""
    r = subprocess.run(CLI + ["--runs", "1", "--warmup", "0", "--op-runs", "1", "--peers", "0", "--format", "png",
                              "--camera-size", "1280x720", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "one shared pool" in r.stdout and "end to end" in r.stdout


def test_flops_agree_with_torch_flop_counter(tmp_path):
    """The fusion graph's dense FLOPs from onnxruntime's node shapes = PyTorch's count of MCOP.fuse."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from mcop_edge.models.checkpoint import load_model
    from mcop_edge.runtime.engine import Engine, EngineOptions

    engine = Engine(MODELS, EngineOptions(warmup=False, profile_prefix=str(tmp_path / "f-"), intra_op_threads=1))
    occ = np.random.default_rng(0).standard_normal((64, 4, 32, 32)).astype(np.float32)
    engine.fuse(occ, np.zeros((8, 32, 32), np.float32), np.zeros((32, 32), bool))
    ours = summarise(read_records(engine.sessions["fusion"].end_profiling()), 1)
    model, _ = load_model(str(Path(MODELS) / "model.pt"))
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model.eval().fuse(torch.from_numpy(occ)[None], torch.zeros(1, 8, 32, 32), torch.zeros(1, 32, 32, dtype=bool))
    theirs = counter.get_total_flops() / 1e9
    assert math.isclose(ours.dense_gflop, theirs, rel_tol=0.1), (ours.dense_gflop, theirs)


def test_node_flops_rules():
    from mcop_edge.runtime.ort_profile import NodeRecord

    conv = NodeRecord("c", "Conv", 1.0, ((1, 16, 8, 8), (32, 16, 3, 3), (32,)), ((1, 32, 8, 8),), "CPU")
    assert node_flops(conv) == (2.0 * 32 * 64 * 16 * 9, 0.0)
    mm = NodeRecord("m", "MatMul", 1.0, ((4, 100, 64), (64, 10)), ((4, 100, 10),), "CPU")
    assert node_flops(mm) == (2.0 * 4 * 100 * 10 * 64, 0.0)
    gemm_t = NodeRecord("g", "Gemm", 1.0, ((64, 100), (10, 64)), ((100, 10),), "CPU")  # transA, transB
    assert node_flops(gemm_t) == (2.0 * 100 * 10 * 64, 0.0)
    add = NodeRecord("a", "Add", 1.0, ((5, 5), (5, 5)), ((5, 5),), "CPU")
    assert node_flops(add) == (0.0, 25.0)


def test_matmul_model_is_a_valid_onnx_graph():
    m = onnx.load_from_string(matmul_model())
    onnx.checker.check_model(m, full_check=True)
    s = ort.InferenceSession(matmul_model(), providers=["CPUExecutionProvider"])
    a, b = np.random.rand(3, 5).astype(np.float32), np.random.rand(5, 2).astype(np.float32)
    np.testing.assert_allclose(s.run(None, {"A": a, "B": b})[0], a @ b, rtol=1e-5)


def test_bad_folders_providers_and_urls_get_clear_errors(tmp_path):
    cases = [(["--models", str(tmp_path / "none")], "model folder .* not found"),
             (["--models", str(tmp_path)], "manifest.json not found"),
             (["--models", MODELS, "--providers", "NoSuchExecutionProvider"], "unknown execution provider"),
             (["--models", MODELS, "--url", "http://127.0.0.1:9"], "--url loads a running daemon"),
             (["--url", f"http://127.0.0.1:{free_port()}"], "no mcop-edge daemon answers"),
             (["--url", "ftp://x"], "--url must be http"),
             (["--runs", "0"], "must be a positive number"),
             (["--camera-size", "big"], "WIDTHxHEIGHT")]
    for args, message in cases:
        r = subprocess.run(CLI + args + ["--quiet"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        import re

        assert re.search(message, r.stderr), (args, r.stderr)
        assert "Traceback" not in r.stderr


def test_load_mode_stops_at_its_bounds(val_bench, tmp_path):
    from mcop_edge.service.demo import uav_frame

    bench = Path(val_bench["out"])
    port = free_port()
    proc = start_daemon(tmp_path, 1, port, uav_frame(bench, "scene_0008", 0, 0).cameras)
    try:
        uav = benchmark_input(bench, 1, "scene_0008", 0).uavs[0]
        url = f"http://127.0.0.1:{port}"
        closed = run_load(LoadConfig(url=url, requests=4, concurrency=2, timeout_s=30), uav, progress=False)
        assert closed["issued"] == 4 and closed["statuses"] == {"200": 4} and closed["errors"] == 0
        assert closed["latency_ms"]["n"] == 4 and _ordered(closed["latency_ms"])
        assert closed["server_total_ms"]["n"] == 4 and closed["server_total_ms"]["p50"] <= closed["latency_ms"]["p50"]
        start = time.perf_counter()
        timed = run_load(LoadConfig(url=url, requests=10_000, rate=20.0, duration_s=1.0, timeout_s=5.0), uav,
                         progress=False)
        assert time.perf_counter() - start < 1.0 + 5.0 + 3.0
        assert timed["issued"] <= 21 and sum(timed["statuses"].values()) == timed["issued"]
        assert timed["mode"] == "rate" and timed["offered_rate"] == 20.0
        with pytest.raises(LoadError, match="exactly one of"):
            LoadConfig(url=url)
    finally:
        stop(proc)


def test_loopback_benchmark_gets_every_peer_answer(val_bench, tmp_path):
    out = tmp_path / "loop.json"
    r = subprocess.run([sys.executable, "-m", "mcop_edge.service.bench_loopback", "--data", val_bench["out"],
                        "--peers", "1", "--requests", "2", "--warmup", "0", "--threads", "1", "--out",
                        str(tmp_path / "run"), "--json", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["statuses"] == {"200": 2} and report["peer_answers"] == {"ok": 2}
    assert {"encode_and_mask", "peers", "fuse", "total"} <= set(report["server_stages_ms"])
