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
import os
import sys
import threading
import time
from pathlib import Path

from .bench_loopback import _free_port, add_common_arguments, finish
from .demo import daemon_toml, post_form, post_frames, start_daemons, stop_processes, uav_frame, wait_ready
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
    ports = [_free_port() for _ in range(K)]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    admission = {k: v for k, v in (("slots", a.slots), ("queue", a.queue)) if v is not None}
    procs, logs = [], []
    try:
        start_daemons(out, [daemon_toml(k + 1, ports[k], a.models, urls[:k] + urls[k + 1:], None, u.cameras,
                                        threads=a.threads, frame_tolerance_ms=1e9, **admission)
                            for k, u in enumerate(frames)], procs, logs, a.serve_python)
        wait_ready(urls, 120, procs)
        post_frames(urls, frames, int(time.time() * 1e6))  # each UAV's frame, which its peers are answered from
        for _ in range(3):  # warm up: every graph, arena and decoder once more
            for url, u in zip(urls, frames):
                post_form(url + "/predict", {"pose": u.pose_json}, [("images", p) for p in u.images])
        with RssPeaks([p.pid for p in procs]) as rss:
            reports, recovery = _offer_load(a, urls, frames, inputs)
            time.sleep(1.0)
        after = [rss_mib(p.pid) for p in procs]
    finally:
        stop_processes(procs, logs)
    daemons = [{"url": urls[k], "idle_rss_mib": rss.idle[k], "peak_rss_mib": rss.peaks[k], "after_rss_mib": after[k],
                "peak_over_idle": rss.peaks[k] / rss.idle[k], "recovery_s": recovery[k],
                **{key: reports[k][key] for key in ("statuses", "issued", "not_sent", "answered_latency_ms",
                                                    "latency_ms")}}
               for k in range(K)]
    return {"scene": scene, "uavs": K, "rate_per_daemon": a.rate, "duration_s": a.duration, "threads": a.threads,
            "slots": a.slots, "queue": a.queue, "cores": os.cpu_count(), "serve_python": a.serve_python,
            "daemons": daemons}


class RssPeaks:
    """The resident memory of some processes when entered (`idle`) and its peak while inside,
    sampled every 0.25 s by a thread."""

    def __init__(self, pids: list[int]) -> None:
        self.pids = pids
        self.idle = [rss_mib(p) for p in pids]
        self.peaks = list(self.idle)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self._stop.is_set():
            for k, pid in enumerate(self.pids):
                v = rss_mib(pid)
                if v is not None:
                    self.peaks[k] = max(self.peaks[k], v)
            time.sleep(0.25)

    def __enter__(self) -> RssPeaks:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _offer_load(a: argparse.Namespace, urls: list[str], frames: list, inputs: list) -> tuple[list[dict], list[float]]:
    """Every daemon offered `a.rate` /predict per second for `a.duration` s at once (open loop);
    the load reports, and per daemon how long after the last request was offered it served a
    /predict again (probing while the load drains; inf after RECOVERY_LIMIT_S)."""
    K = len(urls)
    reports: list[dict] = [{}] * K
    recovery = [float("inf")] * K

    def load(k: int) -> None:
        cfg = LoadConfig(url=urls[k], requests=int(a.rate * a.duration), rate=a.rate, duration_s=a.duration,
                         timeout_s=10.0)
        reports[k] = run_load(cfg, inputs[k], progress=False)

    def recover(k: int) -> None:
        while time.perf_counter() - load_end <= RECOVERY_LIMIT_S:
            if _status(urls[k] + "/predict", frames[k]) == 200:
                recovery[k] = time.perf_counter() - load_end
                return
            time.sleep(0.05)

    loads = [threading.Thread(target=load, args=(k,)) for k in range(K)]
    load_end = time.perf_counter() + a.duration  # when the last request is offered
    for t in loads:
        t.start()
    time.sleep(max(0.0, load_end - time.perf_counter()))
    probes = [threading.Thread(target=recover, args=(k,)) for k in range(K)]
    for t in probes:
        t.start()
    for t in probes + loads:
        t.join()
    return reports, recovery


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
    add_common_arguments(p, "/tmp/mcop-bench-overload")
    p.add_argument("--uavs", type=int, default=4)
    p.add_argument("--rate", type=float, default=10.0, help="/predict per second offered to each daemon")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--slots", type=int, help="the daemons' setting (default: theirs)")
    p.add_argument("--queue", type=int, help="the daemons' setting (default: theirs)")
    p.add_argument("--serve-python", default=sys.executable,
                   help="the Python whose mcop-edge serves (another install: an earlier version, side by side)")
    a = p.parse_args(argv)
    report = run(a)
    return finish(report, render(report), a.json)


if __name__ == "__main__":
    sys.exit(main())
