"""`mcop-edge profile --plot`: a PNG of the p50 time per stage, one stacked bar per model folder
(OpenCV drawing; no plotting library on the drone)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# (label, stages summed into the segment, BGR colour)
SEGMENTS = (("decode", ("decode",), (180, 180, 180)), ("encoder", ("encoder",), (200, 120, 40)),
            ("mask", ("mask",), (60, 180, 240)),
            ("exchange", ("request", "warp_select", "blob_encode", "blob_decode", "aggregate"), (80, 200, 80)),
            ("fusion", ("fusion",), (60, 60, 220)), ("response", ("response",), (160, 80, 160)))
FONT = cv2.FONT_HERSHEY_SIMPLEX


def plot(report: dict, out: str | Path, labels: list[str] | None = None) -> None:
    models = report["models"]
    labels = labels or [m["folder"] for m in models]
    W, left, right, bar, gap, top = 1100, 260, 40, 44, 26, 70
    H = top + len(models) * (bar + gap) + 90
    img = np.full((H, W, 3), 255, np.uint8)
    totals = [sum(m["stages_ms"][s]["p50"] for _, ss, _ in SEGMENTS for s in ss) for m in models]
    scale = (W - left - right) / (max(totals) * 1.08)
    title = (f"p50 per stage, ms ({report['threads']} threads, {report['peers']} peers, {report['runs']} runs; "
             f"{report['source']})")
    cv2.putText(img, title[:110], (16, 32), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (m, label) in enumerate(zip(models, labels)):
        y = top + i * (bar + gap)
        cv2.putText(img, label[:30], (16, y + bar // 2 + 6), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x = float(left)
        for _, stages, colour in SEGMENTS:
            ms = sum(m["stages_ms"][s]["p50"] for s in stages)
            x1 = x + ms * scale
            cv2.rectangle(img, (int(x), y), (max(int(x1), int(x) + 1), y + bar), colour, -1)
            if ms * scale > 46:
                cv2.putText(img, f"{ms:.0f}", (int(x) + 4, y + bar // 2 + 6), FONT, 0.45, (255, 255, 255), 1,
                            cv2.LINE_AA)
            x = x1
        cv2.putText(img, f"{totals[i]:.0f} ms", (int(x) + 6, y + bar // 2 + 6), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    y = H - 40
    x = 16
    for name, _, colour in SEGMENTS:
        cv2.rectangle(img, (x, y - 12), (x + 16, y + 4), colour, -1)
        cv2.putText(img, name, (x + 22, y + 2), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        x += 40 + 11 * len(name)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"cannot write {out}")
