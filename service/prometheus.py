"""A small Prometheus text-format registry (counters, gauges, histograms with labels) for
`GET /metrics`; thread-safe."""

from __future__ import annotations

import bisect
import threading

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0)


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._help: dict[str, tuple[str, str]] = {}  # name → (type, help)
        self._values: dict[tuple[str, tuple], float] = {}
        self._hist: dict[tuple[str, tuple], list] = {}  # → [bucket counts, sum, count]
        self._buckets: dict[str, tuple[float, ...]] = {}

    def counter(self, name: str, help_: str) -> None:
        self._help[name] = ("counter", help_)

    def gauge(self, name: str, help_: str) -> None:
        self._help[name] = ("gauge", help_)

    def histogram(self, name: str, help_: str, buckets: tuple[float, ...] = LATENCY_BUCKETS) -> None:
        self._help[name] = ("histogram", help_)
        self._buckets[name] = buckets

    def inc(self, name: str, value: float = 1.0, **labels) -> None:
        key = (name, tuple(sorted(labels.items())))
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + value

    def set(self, name: str, value: float, **labels) -> None:
        with self._lock:
            self._values[(name, tuple(sorted(labels.items())))] = value

    def observe(self, name: str, value: float, **labels) -> None:
        buckets = self._buckets[name]
        key = (name, tuple(sorted(labels.items())))
        with self._lock:
            h = self._hist.setdefault(key, [[0] * (len(buckets) + 1), 0.0, 0])
            h[0][bisect.bisect_left(buckets, value)] += 1
            h[1] += value
            h[2] += 1

    def render(self) -> str:
        lines = []
        with self._lock:
            for name, (kind, help_) in sorted(self._help.items()):
                lines += [f"# HELP {name} {help_}", f"# TYPE {name} {kind}"]
                if kind == "histogram":
                    for (n, labels), (counts, total, count) in sorted(self._hist.items()):
                        if n != name:
                            continue
                        running = 0
                        for le, c in zip((*self._buckets[name], float("inf")), counts):
                            running += c
                            bound = "+Inf" if le == float("inf") else repr(le)
                            lines.append(f"{name}_bucket{_labels(labels + (('le', bound),))} {running}")
                        lines += [f"{name}_sum{_labels(labels)} {total}", f"{name}_count{_labels(labels)} {count}"]
                else:
                    lines += [f"{name}{_labels(labels)} {v}" for (n, labels), v in sorted(self._values.items())
                              if n == name]
        return "\n".join(lines) + "\n"


def _labels(labels: tuple) -> str:
    if not labels:
        return ""
    body = ",".join(f'{k}="{str(v).replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"'
                    for k, v in labels)
    return "{" + body + "}"
