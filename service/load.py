"""`mcop-edge profile --url`: load on a running daemon's `/predict`, in the two ways load tools
offer (Triton's perf_analyzer, wrk2): a fixed concurrency (closed loop: each of C clients sends
its next request when the last answers) or a fixed offered rate (open loop: requests leave on a
schedule whether or not earlier ones have answered; latency counts from the scheduled time, so a
stalled server is not hidden). Always bounded by a request count and a duration.
"""

from __future__ import annotations

import http.client
import json
import threading
import time
import urllib.parse
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from mcop_edge.runtime.stats import summary

from .profile_input import UavInput


class LoadError(ValueError):
    """Settings of the load mode that cannot work; the message says which."""


@dataclass(frozen=True)
class LoadConfig:
    url: str  # the daemon's base URL, e.g. http://127.0.0.1:8101
    requests: int = 100
    concurrency: int | None = None  # closed loop with this many clients
    rate: float | None = None  # open loop at this many requests per second
    duration_s: float = 60.0  # stop issuing after this long, whatever `requests` says
    timeout_s: float = 10.0  # per request
    collaborate: bool = True
    response_format: str = "json"
    max_in_flight: int = 64  # open loop: requests beyond this many outstanding are counted as not sent

    def __post_init__(self) -> None:
        parts = urllib.parse.urlsplit(self.url)
        if parts.scheme != "http" or not parts.hostname:
            raise LoadError(f"--url must be http://HOST[:PORT], got {self.url!r}")
        if (self.concurrency is None) == (self.rate is None):
            raise LoadError("give exactly one of --concurrency and --rate")
        if self.requests < 1 or self.duration_s <= 0 or self.timeout_s <= 0:
            raise LoadError("--requests, --duration and --timeout must be positive")
        if self.concurrency is not None and not 1 <= self.concurrency <= 256:
            raise LoadError(f"--concurrency must be 1..256, got {self.concurrency}")
        if self.rate is not None and not 0 < self.rate <= 10_000:
            raise LoadError(f"--rate must be in (0, 10000] requests/s, got {self.rate}")


def daemon_info(cfg: LoadConfig) -> dict:
    """The daemon's `/v1/info` (its model's image size and cameras); LoadError when it does not answer."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(cfg.url.rstrip("/") + "/v1/info", timeout=cfg.timeout_s) as r:
            return json.loads(r.read())
    except (OSError, ValueError, urllib.error.URLError) as e:
        raise LoadError(f"no mcop-edge daemon answers at {cfg.url}: {getattr(e, 'reason', e)}") from None


def predict_form(uav: UavInput, fmt: str, collaborate: bool) -> tuple[bytes, str]:
    """The multipart body of a `/predict` as curl sends it: the images and the pose (ENU position,
    MAVLink NED/FRD attitude of a level UAV with the frame's heading)."""
    import math

    from .demo import multipart

    yaw_ned = math.pi / 2 - uav.yaw  # ENU heading of x → NED yaw
    pose = {"position": list(uav.position), "attitude": {"roll": 0.0, "pitch": 0.0, "yaw": yaw_ned}}
    fields = {"pose": json.dumps(pose), "format": fmt, "collaborate": str(collaborate).lower()}
    return multipart(fields, [("images", data) for data in uav.jpegs])


class _Client:
    """One keep-alive HTTP connection per thread."""

    def __init__(self, cfg: LoadConfig) -> None:
        p = urllib.parse.urlsplit(cfg.url)
        self.host, self.port, self.timeout = p.hostname, p.port or 80, cfg.timeout_s
        self.path = (p.path.rstrip("/") or "") + "/predict"
        self.local = threading.local()

    def post(self, body: bytes, ctype: str) -> tuple[str, dict | None, str]:
        """(status: an HTTP code or an error kind, the daemon's summary when it answered 200 (its
        latency_ms per stage, its peers' answers), the start of the answer otherwise)."""
        conn = getattr(self.local, "conn", None)
        if conn is None:
            conn = self.local.conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout)
        try:
            conn.request("POST", self.path, body=body, headers={"Content-Type": ctype})
            r = conn.getresponse()
            data = r.read()
            server = None
            if r.status == 200:
                summary_text = r.getheader("X-MCOP-Summary") or data.decode(errors="replace")
                try:
                    server = json.loads(summary_text)
                except ValueError:
                    server = None
            return str(r.status), server, "" if r.status == 200 else data[:300].decode(errors="replace")
        except TimeoutError:
            self._reset()
            return "timeout", None, f"no answer within {self.timeout} s"
        except (OSError, http.client.HTTPException) as e:
            self._reset()
            return type(e).__name__, None, str(e)

    def _reset(self) -> None:
        conn = getattr(self.local, "conn", None)
        if conn is not None:
            conn.close()
        self.local.conn = None


def run_load(cfg: LoadConfig, uav: UavInput, progress: bool = True) -> dict:
    """Drive `/predict` as `cfg` says; latency percentiles (client side and the daemon's own),
    throughput, and answers by status."""
    from tqdm import tqdm

    body, ctype = predict_form(uav, cfg.response_format, cfg.collaborate)
    client = _Client(cfg)
    lock = threading.Lock()
    latencies, answered, statuses, details, peers = [], [], Counter(), {}, Counter()
    server: dict[str, list[float]] = {}
    bar = tqdm(total=cfg.requests, desc="load", unit="req", disable=not progress, leave=False)
    start = time.perf_counter()
    deadline = start + cfg.duration_s

    def one(scheduled: float) -> None:
        status, answer, detail = client.post(body, ctype)
        done = time.perf_counter()
        with lock:
            statuses[status] += 1
            if status.isdigit():  # any HTTP answer, a 503 included
                answered.append((done - scheduled) * 1e3)
            if detail:
                details.setdefault(status, detail)
            if status == "200":
                latencies.append((done - scheduled) * 1e3)
                if isinstance(answer, dict):
                    for stage, ms in (answer.get("latency_ms") or {}).items():
                        server.setdefault(stage, []).append(float(ms))
                    peers.update(str(p.get("status")) for p in answer.get("peers", []))
            bar.update(1)

    if cfg.concurrency is not None:
        issued, not_sent = _closed_loop(cfg, one, deadline), 0
    else:
        issued, not_sent = _open_loop(cfg, one, start, deadline)
    elapsed = time.perf_counter() - start
    bar.close()
    ok = statuses.get("200", 0)
    return {"url": cfg.url, "mode": "concurrency" if cfg.concurrency is not None else "rate",
            "concurrency": cfg.concurrency, "offered_rate": cfg.rate, "requests_asked": cfg.requests,
            "issued": issued, "not_sent": not_sent, "seconds": elapsed, "throughput_per_s": ok / elapsed,
            "statuses": dict(sorted(statuses.items())), "first_error_detail": details,
            "errors": sum(v for k, v in statuses.items() if k != "200"),
            "latency_ms": summary(latencies), "answered_latency_ms": summary(answered),
            "server_total_ms": summary(server.get("total", [])),
            "server_stages_ms": {k: summary(v) for k, v in server.items()}, "peer_answers": dict(peers),
            "collaborate": cfg.collaborate}


def _closed_loop(cfg: LoadConfig, one, deadline: float) -> int:
    """`cfg.concurrency` clients, each sending its next request when its last one answered; the
    number of requests sent."""
    counter = iter(range(cfg.requests))
    lock = threading.Lock()
    issued = 0

    def worker() -> None:
        nonlocal issued
        while time.perf_counter() < deadline:
            with lock:
                if next(counter, None) is None:
                    return
                issued += 1
            one(time.perf_counter())

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(cfg.concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(cfg.duration_s + cfg.timeout_s + 5)
    return issued


def _open_loop(cfg: LoadConfig, one, start: float, deadline: float) -> tuple[int, int]:
    """Requests on a fixed schedule of `cfg.rate` per second; (sent, not sent because
    `max_in_flight` were outstanding)."""
    issued = not_sent = 0
    in_flight = threading.BoundedSemaphore(cfg.max_in_flight)

    def task(scheduled: float) -> None:
        try:
            one(scheduled)
        finally:
            in_flight.release()

    with ThreadPoolExecutor(max_workers=cfg.max_in_flight) as pool:
        for i in range(cfg.requests):
            scheduled = start + i / cfg.rate
            if scheduled >= deadline:
                break
            time.sleep(max(0.0, scheduled - time.perf_counter()))
            if not in_flight.acquire(blocking=False):
                not_sent += 1
                continue
            issued += 1
            pool.submit(task, scheduled)
    return issued, not_sent


def render_load(r: dict) -> str:
    how = f"concurrency {r['concurrency']}" if r["mode"] == "concurrency" else f"offered {r['offered_rate']:g} req/s"
    skipped = f" ({r['not_sent']} not sent: too many in flight)" if r["not_sent"] else ""
    lines = [f"mcop-edge profile --url {r['url']}: {how}, {r['issued']} of {r['requests_asked']} requests sent"
             f"{skipped} in {r['seconds']:.1f} s, {r['throughput_per_s']:.2f} answered/s",
             "statuses: " + ", ".join(f"{k} × {v}" for k, v in r["statuses"].items())]
    for status, detail in r["first_error_detail"].items():
        lines.append(f"  first {status}: {detail}")
    if r["peer_answers"]:
        lines.append("peer answers: " + ", ".join(f"{k} × {v}" for k, v in sorted(r["peer_answers"].items())))
    stages = r.get("server_stages_ms", {})
    if stages:
        lines.append("daemon p50 per stage: " + ", ".join(f"{k} {v['p50']:.1f} ms" for k, v in stages.items()))
    for name, key in (("client latency", "latency_ms"), ("any answer", "answered_latency_ms"),
                      ("daemon total", "server_total_ms")):
        s = r[key]
        if s.get("n"):
            lines.append(f"{name + ' (ms)':<22}" + "  ".join(f"{c} {s[c]:.1f}" for c in
                                                             ("min", "p50", "p90", "p95", "p99", "max"))
                         + f"  mean {s['mean']:.1f} ± {s['std']:.1f}")
    return "\n".join(lines)
