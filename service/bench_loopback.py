"""The end-to-end latency benchmark of docs/RESULTS.md: one ego daemon and its peers as real
`mcop-edge serve` processes on loopback, the peers holding their frame of a benchmark scene, and
`mcop-edge profile --url` load on the ego's `/predict` (upload, decode, graphs, three peers over
HTTP, response: what a client on the UAV sees).

    python -m mcop_edge.service.bench_loopback --data data/tiny [--models models/zoo/tiny] [--requests 50]
           [--threads 2] [--providers cpu] [--thread-pool shared|per_session] [--no-spinning] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

from mcop_edge.runtime.providers import THREAD_POOLS

from .demo import daemon_toml, post_frames, start_daemons, stop_processes, uav_frame, wait_ready
from .load import LoadConfig, render_load, run_load
from .profile_input import benchmark_input, first_val_scene, read_index


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_common_arguments(p: argparse.ArgumentParser, out: str) -> None:
    """The flags both loopback benchmarks take: what to play, where, and where the report goes."""
    p.add_argument("--data", required=True)
    p.add_argument("--models", default="models/zoo/tiny")
    p.add_argument("--scene")
    p.add_argument("--out", default=out, help="daemon configs and logs")
    p.add_argument("--json")


def finish(report: dict, text: str, json_path: str | None) -> int:
    print(text)
    if json_path:
        Path(json_path).write_text(json.dumps(report, indent=1) + "\n")
    return 0


def run(a: argparse.Namespace) -> dict:
    bench = Path(a.data)
    scene = a.scene or first_val_scene(read_index(bench))
    K = a.peers + 1
    frames = [uav_frame(bench, scene, 0, k) for k in range(K)]
    ports = [_free_port() for _ in range(K)]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    procs, logs = [], []
    extra = {"thread_pool": a.thread_pool, "spinning": not a.no_spinning, "providers": a.providers,
             "frame_tolerance_ms": 1e9}
    try:
        start_daemons(out, [daemon_toml(k + 1, ports[k], a.models, urls[1:] if k == 0 else [], None, u.cameras,
                                        threads=a.threads, **extra) for k, u in enumerate(frames)], procs, logs)
        wait_ready(urls, 120, procs)
        post_frames(urls[1:], frames[1:], int(time.time() * 1e6))  # the peers' frames, which they answer from
        ego = benchmark_input(bench, 1, scene, 0).uavs[0]
        cfg = LoadConfig(url=urls[0], requests=a.requests, concurrency=a.concurrency, rate=a.rate,
                         duration_s=a.duration, timeout_s=30.0)
        for _ in range(a.warmup):  # discarded rounds of the same load
            run_load(cfg, ego, progress=False)
        report = run_load(cfg, ego, progress=not a.quiet)
    finally:
        stop_processes(procs, logs)
    return {**report, "scene": scene, "peers": a.peers, "threads": a.threads, "thread_pool": a.thread_pool,
            "spinning": not a.no_spinning, "providers": a.providers, "models": a.models}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mcop_edge.service.bench_loopback", description=__doc__.split("\n")[0])
    add_common_arguments(p, "/tmp/mcop-bench-loopback")
    p.add_argument("--peers", type=int, default=3)
    p.add_argument("--requests", type=int, default=50)
    p.add_argument("--concurrency", type=int)
    p.add_argument("--rate", type=float)
    p.add_argument("--duration", type=float, default=120.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--providers", nargs="+", default=["cpu"])
    p.add_argument("--thread-pool", default="shared", choices=THREAD_POOLS)
    p.add_argument("--no-spinning", action="store_true")
    p.add_argument("--warmup", type=int, default=1, help="a discarded round of the same load first (default 1)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if a.concurrency is None and a.rate is None:
        a.concurrency = 1
    report = run(a)
    return finish(report, render_load(report), a.json)


if __name__ == "__main__":
    sys.exit(main())
