"""Latency summaries: the percentiles every benchmark tool prints (trtexec, perf_analyzer)."""

from __future__ import annotations

import numpy as np

PERCENTILES = (50, 90, 95, 99)


def summary(values_ms: list[float] | np.ndarray) -> dict:
    """min, p50, p90, p95, p99, max, mean and std (ms) of `values_ms`, and their count."""
    a = np.asarray(values_ms, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    q = np.percentile(a, PERCENTILES)
    return {"n": int(a.size), "min": float(a.min()), **{f"p{p}": float(v) for p, v in zip(PERCENTILES, q)},
            "max": float(a.max()), "mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0}
