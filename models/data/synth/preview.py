"""Contact sheet of one benchmark frame: each UAV's images beside top-down maps of its labels, of
what its own cameras observe (`mask_camera`) and of what the swarm observes (`mask_swarm`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime.classes import CLASS_COLORS_RGB, CLASS_NAMES, FREE
from mcop_edge.runtime.topdown import top_down

from ..frame import SwarmFrame

CELL = 3  # preview pixels per BEV cell (64 cells -> 192 px)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _bev_tile(rgb: np.ndarray, text: str) -> np.ndarray:
    big = cv2.resize(rgb, None, fx=CELL, fy=CELL, interpolation=cv2.INTER_NEAREST)
    c = (big.shape[1] // 2, big.shape[0] // 2)
    cv2.arrowedLine(big, c, (c[0], c[1] - 18), (255, 0, 0), 2, tipLength=0.4)  # the UAV, heading up
    return _label(big, text)


def _fit(img: np.ndarray, height: int) -> np.ndarray:
    scale = height / img.shape[0]
    return cv2.resize(img, (int(round(img.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)


def contact_sheet(frame: SwarmFrame) -> np.ndarray:
    """RGB uint8 contact sheet of all UAVs of `frame`."""
    rows = []
    for k in range(frame.num_uavs):
        sem, cam, swarm = frame.semantics[k], frame.mask_camera[k], frame.mask_swarm[k]
        h = sem.shape[0] * CELL
        tiles = [_label(_fit(img, h), f"uav {k} {name}") for img, name in zip(frame.images[k], frame.camera_names)]
        tiles += [_bev_tile(top_down(sem), "labels (all)"),
                  _bev_tile(top_down(sem, cam), f"mask_camera {cam.mean():.0%}"),
                  _bev_tile(top_down(sem, swarm), f"mask_swarm {swarm.mean():.0%}")]
        gap = np.full((h, 4, 3), 255, np.uint8)
        rows.append(np.hstack([t for tile in tiles for t in (tile, gap)][:-1]))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    legend = np.full((24, width, 3), 255, np.uint8)
    x = 4
    for c in range(FREE):
        cv2.rectangle(legend, (x, 6), (x + 12, 18), tuple(int(v) for v in CLASS_COLORS_RGB[c]), -1)
        cv2.putText(legend, CLASS_NAMES[c], (x + 16, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 26 + 8 * len(CLASS_NAMES[c])
    title = f"{frame.scene} frame {frame.frame}   dark = not observed   arrow = UAV heading"
    cv2.putText(legend, title, (x + 10, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([legend] + rows)


def write_preview(frame: SwarmFrame, path: str | Path) -> Path:
    """Write the contact sheet of `frame` as PNG to `path`."""
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(contact_sheet(frame), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write preview {path}")
    return path
