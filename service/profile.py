"""`mcop-edge profile`: where one frame's time goes on this board. For each model folder it times
every stage the daemon runs (decode and resize, the three graphs, warp and select, blob encode and
decode, aggregation, response encoding) over the same frame, rounds interleaved across folders so
that a busy machine slows all of them alike; then onnxruntime's per-operator profile, the FLOPs of
each graph against this machine's matmul rate, cold start, memory and bytes per transmission.

End to end is the ego's critical path with its peers answering in parallel on their own boards:
every ego stage plus the slowest peer's selection and blob encoding (no network time; `--url`
measures a running daemon over HTTP).
"""

from __future__ import annotations

import math
import os
import resource
import tempfile
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from mcop_edge.runtime import codec, node
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.blob_size import VALUE_DTYPES
from mcop_edge.runtime.collab import aggregate
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.images import decode_image, fit_to_model
from mcop_edge.runtime.manifest import GRAPH_NAMES, ModelError, read_manifest
from mcop_edge.runtime.ort_profile import GraphProfile, matmul_gflops, merge_traces, read_records, summarise
from mcop_edge.runtime.providers import CPU, THREAD_POOLS, physical_cores, share_thread_pool
from mcop_edge.runtime.stats import summary

from .profile_input import SwarmInput, UavInput, benchmark_input, synthetic_input
from .responses import FORMATS, prediction_body

STAGES = ("decode", "encoder", "mask", "request", "warp_select", "blob_encode", "blob_decode", "aggregate",
          "fusion", "response")
GRAPH_STAGES = ("encoder", "mask", "fusion")
TORCH_GAP_S = 0.05  # pause between the onnxruntime and PyTorch stages of a round (--compare-torch)


@dataclass(frozen=True)
class ProfileConfig:
    models: tuple[str, ...]
    runs: int = 50
    warmup: int = 5
    threads: int = 0  # onnxruntime intra-op threads (0: its default)
    providers: tuple[str, ...] = ("cpu",)
    openvino_precision: str = "f32"
    thread_pool: str = "shared"  # shared: one pool for every session of the process; per_session
    allow_spinning: bool = True  # per-session pools only
    peers: int = 3
    data: str | None = None  # benchmark folder; a synthetic frame without it
    scene: str | None = None
    frame: int = 0
    camera_size: tuple[int, int] | None = None  # re-encode the images at this native (W, H)
    budget: int | None = None  # byte budget of the ego's requests
    value_dtype: str = "fp16"
    response_format: str = "json"
    op_runs: int = 10  # runs under onnxruntime's profiler (operator table, FLOPs)
    top: int = 8
    trace: str | None = None
    compare_torch: bool = False
    checkpoint: str | None = None  # for --compare-torch (default: model.pt in the model folder)

    def __post_init__(self) -> None:
        if not self.models:
            raise ValueError("give at least one model folder")
        for name in ("runs", "op_runs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.warmup < 0 or self.threads < 0 or self.peers < 0:
            raise ValueError("warmup, threads and peers must be non-negative")
        if self.value_dtype not in VALUE_DTYPES:
            raise ValueError(f"value dtype must be one of {VALUE_DTYPES}")
        if self.thread_pool not in THREAD_POOLS:
            raise ValueError(f"thread pool must be one of {THREAD_POOLS}")
        if self.response_format not in FORMATS:
            raise ValueError(f"response format must be one of {FORMATS}")


@dataclass
class ModelRun:
    """One model folder's engine, its peers' frames, and the samples of every stage."""

    folder: str
    engine: Engine
    inputs: SwarmInput
    cfg: ProfileConfig
    cold_start_s: float
    rss_after_load_mib: float
    peers: list[tuple[node.Node, node.Frame]] = field(default_factory=list)  # each peer and its frame
    samples: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in (*STAGES, "end_to_end")})
    torch: object | None = None
    torch_samples: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in GRAPH_STAGES})
    last: dict = field(default_factory=dict)  # the arrays of the latest chain

    @cached_property
    def asker(self) -> node.Node:
        """The ego's node (UAV 0), which asks the peers with the configured byte budget."""
        return node.Node(self.engine, node.NodeConfig(uav_id=0, byte_budget=self.cfg.budget))

    def decode(self, uav: UavInput) -> tuple[np.ndarray, np.ndarray]:
        """The daemon's decode stage: images at the model size [N, H, W, 3] and ego_to_pixel [N, 4, 4]."""
        size = self.engine.manifest.image_size
        images, mats = [], []
        for data, K, cam in zip(uav.jpegs, uav.intrinsics, uav.cam_from_ego):
            img, K_fit = fit_to_model(decode_image(data), K, size)
            images.append(img)
            mats.append(G.ego_to_pixel(K_fit, cam))
        return np.stack(images), np.array(mats, dtype=np.float32)

    def prepare_peers(self) -> None:
        for j, uav in enumerate(self.inputs.uavs[1:], start=1):
            images, e2p = self.decode(uav)
            peer = node.Node(self.engine, node.NodeConfig(uav_id=j, value_dtype=self.cfg.value_dtype))
            frame = peer.encode(images, e2p, uav.world_from_ego, uav.altitude, self.inputs.timestamp_us)
            self.peers.append((peer, frame))

    def chain(self, record: bool, spans: list | None = None) -> dict:
        """One frame of the ego through every stage; returns the arrays the later reports need."""
        man, ego, ts = self.engine.manifest, self.inputs.uavs[0], self.inputs.timestamp_us
        t: dict[str, float] = {}
        clock = _Clock(t, spans)
        with clock("decode"):
            images, e2p = self.decode(ego)
        with clock("encoder"):
            enc = self.engine.encode(images, e2p)
        with clock("mask"):
            m = self.engine.mask(enc["bev_feat"], ego.altitude)
        with clock("request"):
            state = node.UavState(enc["occ_feat"], enc["bev_feat"], m["quality"], m["support"], m["request"],
                                  ego.world_from_ego)
            message = self.asker.ask(node.Frame(ts, state, ego.altitude))
        blobs, peer_ms = [], []
        for j, (peer, frame) in enumerate(self.peers, start=1):
            p: dict[str, float] = {}
            pclock = _Clock(p, spans, f"peer {j} ")
            with pclock("warp_select"):
                request = peer.read_request(message)
                feats, cells = peer.selection(frame, request)
            with pclock("blob_encode"):
                blobs.append(peer.pack(frame, request, feats, cells))
            peer_ms.append(p)
        slowest = max(peer_ms, key=lambda p: p["warp_select"] + p["blob_encode"]) if peer_ms else \
            {"warp_select": 0.0, "blob_encode": 0.0}
        t |= slowest
        with clock("blob_decode"):
            read = [node.read_blob(b, man, 0) for b in blobs]
            feats, cells = [b.dense() for b in read], [b.cells for b in read]
        with clock("aggregate"):
            received, mask = aggregate(feats, cells, (man.bev_channels, *man.bev.shape))
        with clock("fusion"):
            out = self.engine.fuse(enc["occ_feat"], received, mask)
        with clock("response"):
            prediction_body(self.cfg.response_format, {"uav_id": 0, "timestamp_us": ts},
                                      out["labels"], out["confidence"], mask, m["request"], m["support"])
        t["end_to_end"] = sum(t[s] for s in STAGES)
        if record:
            for k, v in t.items():
                self.samples[k].append(v)
        self.last = {"enc": enc, "mask": m, "received": received, "received_mask": mask, "images": images,
                     "e2p": e2p}
        return self.last

    def time_torch(self, arrays: dict, record: bool) -> None:
        stages = self.torch
        ego = self.inputs.uavs[0]
        for name, call in (("encoder", lambda: stages.encoder(arrays["images"], arrays["e2p"])),
                           ("mask", lambda: stages.mask(arrays["enc"]["bev_feat"], ego.altitude)),
                           ("fusion", lambda: stages.fusion(arrays["enc"]["occ_feat"], arrays["received"],
                                                            arrays["received_mask"]))):
            start = time.perf_counter()
            call()
            if record:
                self.torch_samples[name].append((time.perf_counter() - start) * 1e3)


class _Clock:
    """`with clock("stage"):` stores the block's milliseconds in `times` (and a trace span)."""

    def __init__(self, times: dict, spans: list | None, prefix: str = "") -> None:
        self.times, self.spans, self.prefix = times, spans, prefix

    def __call__(self, stage: str):
        self.stage = stage
        return self

    def __enter__(self):
        self.start = time.perf_counter()

    def __exit__(self, *exc):
        end = time.perf_counter()
        self.times[self.stage] = (end - self.start) * 1e3
        if self.spans is not None:
            self.spans.append((self.prefix + self.stage, self.start, end))


def run_profile(cfg: ProfileConfig, progress: bool = True) -> dict:
    """Profile every model folder of `cfg`; returns the report (docs/PROFILE.md lists its fields)."""
    if cfg.thread_pool == "shared":
        share_thread_pool(cfg.threads)
    engine_options = EngineOptions(providers=cfg.providers, intra_op_threads=cfg.threads,
                                   allow_spinning=cfg.allow_spinning, openvino_precision=cfg.openvino_precision,
                                   warmup=False)
    first = read_manifest(cfg.models[0])
    K = cfg.peers + 1
    if cfg.data:
        inputs = benchmark_input(cfg.data, K, cfg.scene, cfg.frame, cfg.camera_size)
    else:
        inputs = synthetic_input(first.image_size, first.num_cameras, K, cfg.camera_size)
    runs = []
    for folder in cfg.models:
        start = time.perf_counter()
        engine = Engine(folder, engine_options)
        cold = time.perf_counter() - start
        if engine.manifest.num_cameras != len(inputs.uavs[0].jpegs):
            raise ModelError(f"{folder} takes {engine.manifest.num_cameras} camera(s); the frame has "
                             f"{len(inputs.uavs[0].jpegs)}")
        run = ModelRun(folder, engine, inputs, cfg, cold, _rss_mib())
        run.prepare_peers()
        if cfg.compare_torch:
            run.torch = _torch_stages(cfg.checkpoint or _checkpoint_of(engine), cfg.threads)
        runs.append(run)
    from tqdm import tqdm

    for i in tqdm(range(cfg.warmup + cfg.runs), desc="profile", unit="round", disable=not progress,
                  leave=False):
        for run in runs:
            arrays = run.chain(record=i >= cfg.warmup)
            if run.torch is not None:  # idle gaps: neither runtime's spinning threads steal the other's cores
                time.sleep(TORCH_GAP_S)
                run.time_torch(arrays, record=i >= cfg.warmup)
                time.sleep(TORCH_GAP_S)
    rate = matmul_gflops(cfg.threads)  # 0: the default count, as the graphs (and the shared pool) have
    models = [_report(run, engine_options, rate, cfg) for run in runs]
    if cfg.trace:
        _write_trace(runs[0], engine_options, cfg.trace)
    return {"source": inputs.source, "peers": cfg.peers, "runs": cfg.runs, "warmup": cfg.warmup,
            "threads": cfg.threads or physical_cores(), "threads_setting": cfg.threads,
            "thread_pool": cfg.thread_pool, "allow_spinning": cfg.allow_spinning, "matmul_gflops": rate,
            "budget": cfg.budget,
            "value_dtype": cfg.value_dtype, "response_format": cfg.response_format,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "models": models,
            "machine": {"cpus": os.cpu_count(), "physical_cores": physical_cores()}}


def _report(run: ModelRun, options: EngineOptions, rate: float, cfg: ProfileConfig) -> dict:
    man = run.engine.manifest
    stages = {s: summary(v) for s, v in run.samples.items()}
    graph_ms = [sum(run.samples[g][i] for g in GRAPH_STAGES) for i in range(len(run.samples["encoder"]))]
    stages["graphs"] = summary(graph_ms)
    ops, flops = _operator_profiles(run, options, cfg)
    graphs = {}
    for g in GRAPH_STAGES:
        prof: GraphProfile = flops[g]
        floor_ms = (prof.dense_gflop + prof.other_gflop) / rate * 1e3
        graphs[g] = {"dense_gflop": prof.dense_gflop, "other_gflop": prof.other_gflop, "floor_ms": floor_ms,
                     "p50_over_floor": stages[g]["p50"] / floor_ms if floor_ms else math.inf,
                     "achieved_gflops": (prof.dense_gflop + prof.other_gflop) / stages[g]["p50"] * 1e3,
                     "cold_start_s": run.engine.load_seconds[g],
                     "top_ops": ops[g].ops[: cfg.top], "top_nodes": ops[g].nodes,
                     "provider_share": ops[g].providers}
    overhead = [e - g for e, g in zip(run.samples["end_to_end"], graph_ms)]
    report = {"folder": run.folder, "precision": man.precision, "fingerprint": man.fingerprint,
              "providers": run.engine.providers, "cold_start_s": run.cold_start_s, "stages_ms": stages,
              "overhead_ms": summary(overhead),
              "overhead_share_p50": float(np.median(overhead) / np.median(graph_ms)) if graph_ms else None,
              "graphs": graphs, "rss_after_load_mib": run.rss_after_load_mib, "rss_after_runs_mib": _rss_mib(),
              "bytes_per_transmission": _transmissions(run, cfg)}
    if run.torch is not None:
        report["torch"] = {g: {**summary(run.torch_samples[g]),
                               "ort_speedup_p50": float(np.median(run.torch_samples[g]) / stages[g]["p50"])}
                           for g in GRAPH_STAGES}
    return report


def _operator_profiles(run: ModelRun, options: EngineOptions,
                       cfg: ProfileConfig) -> tuple[dict[str, GraphProfile], dict[str, GraphProfile]]:
    """Per graph: (onnxruntime's profile under the run's providers, the profile that gives the
    FLOPs). FLOPs need per-node shapes, so when another provider ran the graphs they come from one
    run of the same graphs on the CPU provider."""
    with tempfile.TemporaryDirectory(prefix="mcop-profile-") as tmp:
        ops = _profiled(run, options, cfg.op_runs, f"{tmp}/run-", cfg.top)
        if run.engine.providers[0] == CPU:
            return ops, ops
        cpu = EngineOptions(providers=(CPU,), intra_op_threads=options.intra_op_threads, warmup=False,
                            graphs_for=run.engine.providers[0])
        return ops, _profiled(run, cpu, 1, f"{tmp}/cpu-", cfg.top)


def _profiled(run: ModelRun, options: EngineOptions, runs: int, prefix: str, top: int) -> dict[str, GraphProfile]:
    from dataclasses import replace

    engine = Engine(run.folder, replace(options, profile_prefix=prefix, check_sha256=False))
    shadow = ModelRun(run.folder, engine, run.inputs, run.cfg, 0.0, 0.0, peers=run.peers)
    for _ in range(runs):
        shadow.chain(record=False)
    return {g: summarise(read_records(engine.sessions[g].end_profiling()), runs, top) for g in GRAPH_NAMES}


def _transmissions(run: ModelRun, cfg: ProfileConfig) -> dict:
    """Bytes of each peer's blob for the ego's request, fp16 and int8, at the configured budget."""
    man, ego = run.engine.manifest, run.inputs.uavs[0]
    wanted = run.last["mask"]["request"]  # the ego's request mask in the timed rounds
    request = codec.Request(0, run.inputs.timestamp_us, ego.position, ego.yaw, b"", wanted, cfg.budget)
    out = {"threshold": man.quality.threshold, "budget": cfg.budget, "requested_cells": int(wanted.sum())}
    for dtype in VALUE_DTYPES:
        sizes = [len(peer.blob(frame, request, dtype)) for peer, frame in run.peers]
        out[dtype] = {"per_peer": sizes, "mean": float(np.mean(sizes)) if sizes else 0.0}
    return out


def _write_trace(run: ModelRun, options: EngineOptions, path: str) -> None:
    """One Chrome trace: the stages of one profiled frame and onnxruntime's nodes of each graph."""
    import json
    from dataclasses import replace

    with tempfile.TemporaryDirectory(prefix="mcop-trace-") as tmp:
        engine = Engine(run.folder, replace(options, profile_prefix=f"{tmp}/t-", check_sha256=False))
        shadow = ModelRun(run.folder, engine, run.inputs, run.cfg, 0.0, 0.0, peers=run.peers)
        shadow.chain(record=False)  # warm
        spans: list = []
        origin = min(engine.load_started.values())
        shadow.chain(record=False, spans=spans)
        stage_events = [{"name": n, "ph": "X", "ts": (a - origin) * 1e6, "dur": (b - a) * 1e6, "tid": 1,
                         "cat": "stage"} for n, a, b in spans]
        parts = [("mcop-edge stages", stage_events)]
        for g in GRAPH_NAMES:
            events = json.loads(Path(engine.sessions[g].end_profiling()).read_text())
            shift = (engine.load_started[g] - origin) * 1e6
            parts.append((f"onnxruntime {g}", [{**e, "ts": e.get("ts", 0) + shift} for e in events]))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    merge_traces(parts, path)


def _checkpoint_of(engine: Engine) -> str:
    """The folder's model.pt, else the checkpoint its export recorded."""
    local = engine.dir / "model.pt"
    if local.is_file():
        return str(local)
    return str(engine.manifest.raw.get("export", {}).get("checkpoint") or local)


def _torch_stages(checkpoint: str, threads: int):
    try:
        from mcop_edge.models.torch_stages import TorchStages
    except ModuleNotFoundError as e:
        raise ModelError(f"--compare-torch needs the train extra ({e.name} is missing): "
                         "pip install -c constraints.txt \"mcop-edge[train]\"") from None
    if not Path(checkpoint).is_file():
        raise ModelError(f"--compare-torch needs the checkpoint: {checkpoint} not found (give --checkpoint)")
    return TorchStages(checkpoint, threads)


def _rss_mib() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return float("nan")
