"""The overload benchmark of docs/RESULTS.md ("Load and memory"): a whole swarm of `mcop-edge
serve` processes on loopback (each UAV's peers are all the others), every daemon offered a fixed
rate of `/predict` (open loop, `mcop-edge profile --url`'s load) for a while; each daemon's
resident memory sampled every 0.25 s (from /proc, the figure `/metrics` also reports as
process_resident_memory_bytes); then how long until each serves a `/predict` again.

    python -m mcop_edge.service.bench_overload --data data/tiny [--uavs 4] [--rate 10] [--duration 10]
           [--threads 1] [--slots N] [--queue N] [--serve-python PYTHON] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

from .bench_loopback import _free_port
from .demo import daemon_toml, post_form, post_frames, start_serve, stop_processes, uav_frame, wait_ready
from .load import LoadConfig, run_load
from .profile_input import benchmark_input, first_val_scene, read_index

RECOVERY_LIMIT_S = 60.0


def rss_mib(pid: int) -> float | None:
    """Resident memory of a process (Linux /proc), whether or not it answers HTTP."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    line = next((x for x in text.splitlines() if x.startswith("VmRSS:")), None)
    return float(line.split()[1]) / 1024 if line else None


def _status(url: str, u) -> int:
    """The status of one /predict, 0 when it gets no answer within 2 s."""
    try:
        return post_form(url, {"pose": u.pose_json}, [("images", p) for p in u.images], timeout=2.0)[0]
    except OSError:  # a timeout or a refused connection
        return 0


def run(a: argparse.Namespace) -> dict:
    bench = Path(a.data)
    scene = a.scene or first_val_scene(read_index(bench))
    K = a.uavs
    frames = [uav_frame(bench, scene, 0, k) for k in range(K)]
    inputs = benchmark_input(bench, K, scene, 0).uavs
    urls = [f"http://127.0.0.1:{_free_port()}" for _ in range(K)]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    procs, logs = [], []
    try:
        for k, u in enumerate(frames):
            cfg = out / f"uav{k + 1}.toml"
            port = int(urls[k].rsplit(":", 1)[1])
            peers = [x for j, x in enumerate(urls) if j != k]
            admission = {k: v for k, v in (("slots", a.slots), ("queue", a.queue)) if v is not None}
            cfg.write_text(daemon_toml(k + 1, port, a.models, peers, None, u.cameras, threads=a.threads,
                                       frame_tolerance_ms=1e9, **admission))
            proc, log_file = start_serve(cfg, out / f"uav{k + 1}.log", a.serve_python)
            procs.append(proc)
            logs.append(log_file)
        wait_ready(urls, 120, procs)
        post_frames(urls, frames, int(time.time() * 1e6))  # each UAV's frame, which its peers are answered from
        for _ in range(3):  # warm up: every graph, arena and decoder once more
            for url, u in zip(urls, frames):
                post_form(url + "/predict", {"pose": u.pose_json}, [("images", p) for p in u.images])
        idle = [rss_mib(p.pid) for p in procs]
        peaks = list(idle)
        stop = threading.Event()

        def sample() -> None:
            while not stop.is_set():
                for k, proc in enumerate(procs):
                    v = rss_mib(proc.pid)
                    if v is not None:
                        peaks[k] = max(peaks[k], v)
                time.sleep(0.25)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        reports: list[dict | None] = [None] * K

        def load(k: int) -> None:
            cfg = LoadConfig(url=urls[k], requests=int(a.rate * a.duration), rate=a.rate, duration_s=a.duration,
                             timeout_s=10.0)
            reports[k] = run_load(cfg, inputs[k], progress=False)

        threads = [threading.Thread(target=load, args=(k,)) for k in range(K)]
        load_end = time.perf_counter() + a.duration  # when the last request is offered
        for t in threads:
            t.start()
        time.sleep(max(0.0, load_end - time.perf_counter()))
        recovery = [0.0] * K

        def recover(k: int) -> None:  # how long until this daemon serves a /predict again (at most 60 s)
            u = frames[k]
            while _status(urls[k] + "/predict", u) != 200:
                if time.perf_counter() - load_end > RECOVERY_LIMIT_S:
                    recovery[k] = float("inf")
                    return
                time.sleep(0.05)
            recovery[k] = time.perf_counter() - load_end

        probes = [threading.Thread(target=recover, args=(k,)) for k in range(K)]  # while the load drains
        for t in probes:
            t.start()
        for t in probes + threads:
            t.join()
        time.sleep(1.0)
        stop.set()
        sampler.join()
        after = [rss_mib(p.pid) for p in procs]
    finally:
        stop_processes(procs, logs)
    daemons = [{"url": urls[k], "idle_rss_mib": idle[k], "peak_rss_mib": peaks[k], "after_rss_mib": after[k],
                "peak_over_idle": peaks[k] / idle[k], "recovery_s": recovery[k], "statuses": reports[k]["statuses"],
                "issued": reports[k]["issued"], "not_sent": reports[k]["not_sent"],
                "answered_latency_ms": reports[k]["answered_latency_ms"], "latency_ms": reports[k]["latency_ms"]}
               for k in range(K)]
    return {"scene": scene, "uavs": K, "rate_per_daemon": a.rate, "duration_s": a.duration, "threads": a.threads,
            "slots": a.slots, "queue": a.queue, "cores": os.cpu_count(), "serve_python": a.serve_python,
            "daemons": daemons}


def render(r: dict) -> str:
    lines = [f"{r['uavs']} daemons on {r['cores']} cores, each offered {r['rate_per_daemon']:g} /predict per s for "
             f"{r['duration_s']:g} s (slots {r['slots'] or 'default'}, queue {r['queue'] or 'default'}, "
             f"{r['threads']} thread(s) each; {r['serve_python']})",
             f"{'daemon':<24} {'sent':>5} {'200':>5} {'503':>5} {'other':>5} {'max ms':>8} {'p50 200':>8} "
             f"{'idle MiB':>9} {'peak MiB':>9} {'peak/idle':>9} {'recovery s':>10}"]
    for d in r["daemons"]:
        st = d["statuses"]
        other = sum(v for k, v in st.items() if k not in ("200", "503"))
        lat, ok = d["answered_latency_ms"], d["latency_ms"]
        lines.append(f"{d['url']:<24} {d['issued']:>5} {st.get('200', 0):>5} {st.get('503', 0):>5} {other:>5} "
                     f"{lat.get('max', float('nan')):>8.0f} {ok.get('p50', float('nan')):>8.0f} "
                     f"{d['idle_rss_mib']:>9.0f} {d['peak_rss_mib']:>9.0f} {d['peak_over_idle']:>9.2f} "
                     f"{d['recovery_s']:>10.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mcop_edge.service.bench_overload", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", default="models/zoo/tiny")
    p.add_argument("--scene")
    p.add_argument("--uavs", type=int, default=4)
    p.add_argument("--rate", type=float, default=10.0, help="/predict per second offered to each daemon")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--slots", type=int, help="the daemons' setting (default: theirs)")
    p.add_argument("--queue", type=int, help="the daemons' setting (default: theirs)")
    p.add_argument("--serve-python", default=sys.executable,
                   help="the Python whose mcop-edge serves (another install: an earlier version, side by side)")
    p.add_argument("--out", default="/tmp/mcop-bench-overload", help="daemon configs and logs")
    p.add_argument("--json")
    a = p.parse_args(argv)
    report = run(a)
    print(render(report))
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
