"""The body of a `/predict` answer in each format (json, npz, png), as bytes: the daemon sends it and
`mcop-edge profile` times it."""

from __future__ import annotations

import base64
import io
import json

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES
from mcop_edge.runtime.images import encode_png
from mcop_edge.runtime.topdown import top_down

FORMATS = ("json", "npz", "png")
MEDIA_TYPES = {"json": "application/json", "npz": "application/x-npz", "png": "image/png"}


def prediction_body(fmt: str, summary: dict, labels: np.ndarray, confidence: np.ndarray, received_mask: np.ndarray,
                    request: np.ndarray, support: np.ndarray) -> tuple[bytes, str]:
    """(body, media type). json carries the summary and the labels [X, Y, Z] as base64; npz and png
    leave the summary to the X-MCOP-Summary header."""
    if fmt == "npz":
        buf = io.BytesIO()
        np.savez_compressed(buf, labels=labels, confidence=confidence, received_mask=received_mask,
                            request=request, support=support)
        return buf.getvalue(), MEDIA_TYPES[fmt]
    if fmt == "png":
        return encode_png(np.repeat(np.repeat(top_down(labels), 4, 0), 4, 1)), MEDIA_TYPES[fmt]
    if fmt != "json":
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    counts = np.bincount(labels.reshape(-1), minlength=len(CLASS_NAMES))
    body = {**summary, "shape": list(labels.shape), "layout": "[X, Y, Z] uint8 class ids",
            "class_counts": {n: int(c) for n, c in zip(CLASS_NAMES, counts)},
            "mean_confidence": round(float(confidence.mean()), 4),
            "labels_b64": base64.b64encode(labels.tobytes()).decode()}
    return json.dumps(body, separators=(",", ":")).encode(), MEDIA_TYPES[fmt]
