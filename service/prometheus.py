"""The daemon's Prometheus metrics (`GET /metrics`), on prometheus_client with a registry of its
own: the process (resident memory, CPU, open files) plus what the daemon counts. Thread-safe."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector, generate_latest

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class DaemonMetrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        ProcessCollector(registry=r)  # process_resident_memory_bytes, process_cpu_seconds_total, ...
        self.requests = Counter("mcop_requests_total", "HTTP requests by endpoint and status", ["endpoint", "status"],
                                registry=r)
        self.stage = Histogram("mcop_stage_seconds", "latency per stage (encode_and_mask, peers, fuse, total)",
                               ["stage"], buckets=LATENCY_BUCKETS, registry=r)
        self.blob_bytes_sent = Counter("mcop_blob_bytes_sent_total", "bytes of MBEV blobs sent to peers", registry=r)
        self.blob_bytes_received = Counter("mcop_blob_bytes_received_total", "bytes of MBEV blobs received from peers",
                                           registry=r)
        self.peer_answers = Counter("mcop_peer_answers_total",
                                    "peer answers by peer and status (ok, no_frame, timeout, error)",
                                    ["peer", "status"], registry=r)
        self.pose_age = Gauge("mcop_pose_age_seconds", "age of the newest MAVLink pose sample", registry=r)
        self.in_flight = Gauge("mcop_requests_in_flight", "requests admitted and not yet answered, by class",
                               ["kind"], registry=r)
        self.shed = Counter("mcop_requests_shed_total", "requests answered 503 unserved, by class and reason",
                            ["kind", "reason"], registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
