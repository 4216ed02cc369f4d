"""Training augmentation of one camera image with its calibration kept consistent: random scale
and crop (intrinsics updated), colour jitter, and GridMask."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    scale: tuple[float, float] = (0.9, 1.1)  # random zoom; the crop keeps the image size
    brightness: float = 0.2  # ± relative
    contrast: float = 0.2
    saturation: float = 0.2
    gridmask_prob: float = 0.5  # probability of GridMask on an image
    gridmask_ratio: float = 0.4  # masked share of each grid period, per axis


def scale_crop(image: np.ndarray, K: np.ndarray, scale: float, offset: tuple[int, int]) -> tuple[np.ndarray,
                                                                                                 np.ndarray]:
    """Zoom image [H, W, 3] by `scale`, then take the window of the original size starting at
    `offset` (x, y) of the zoomed image (zeros where it runs out). Returns the image and the new K."""
    H, W = image.shape[:2]
    Ws, Hs = int(round(W * scale)), int(round(H * scale))
    zoomed = cv2.resize(image, (Ws, Hs), interpolation=cv2.INTER_LINEAR)
    out = np.zeros_like(image)
    ox, oy = offset
    xs, ys = max(ox, 0), max(oy, 0)
    xe, ye = min(ox + W, Ws), min(oy + H, Hs)
    out[ys - oy:ye - oy, xs - ox:xe - ox] = zoomed[ys:ye, xs:xe]
    sx, sy = Ws / W, Hs / H
    # pixel centres at integers: u' = sx·(u + 0.5) - 0.5 - ox
    A = np.array([[sx, 0.0, 0.5 * sx - 0.5 - ox], [0.0, sy, 0.5 * sy - 0.5 - oy], [0.0, 0.0, 1.0]])
    return out, A @ K


def color_jitter(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    x = image.astype(np.float32)
    x = x * rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    mean = x.mean()
    x = (x - mean) * rng.uniform(1 - cfg.contrast, 1 + cfg.contrast) + mean
    grey = x.mean(-1, keepdims=True)
    x = (x - grey) * rng.uniform(1 - cfg.saturation, 1 + cfg.saturation) + grey
    return np.clip(x, 0, 255).astype(np.uint8)


def grid_mask(image: np.ndarray, rng: np.random.Generator, ratio: float) -> np.ndarray:
    """GridMask: zero squares on a regular grid with a random period and phase."""
    H, W = image.shape[:2]
    period = int(rng.integers(max(4, min(H, W) // 8), max(5, min(H, W) // 3)))
    keep = int(period * (1 - ratio))
    ox, oy = rng.integers(0, period, 2)
    yy = ((np.arange(H) + oy) % period) >= keep
    xx = ((np.arange(W) + ox) % period) >= keep
    out = image.copy()
    out[yy[:, None] & xx[None, :]] = 0
    return out


def augment_camera(image: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                   cfg: AugmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """One random augmentation of an image and its intrinsics."""
    H, W = image.shape[:2]
    s = rng.uniform(*cfg.scale)
    ox = int(rng.integers(min(0, round(W * s) - W), max(0, round(W * s) - W) + 1))
    oy = int(rng.integers(min(0, round(H * s) - H), max(0, round(H * s) - H) + 1))
    image, K = scale_crop(image, K, s, (ox, oy))
    image = color_jitter(image, rng, cfg)
    if rng.random() < cfg.gridmask_prob:
        image = grid_mask(image, rng, cfg.gridmask_ratio)
    return image, K
