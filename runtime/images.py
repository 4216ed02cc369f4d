"""Camera images on the UAV: decode what arrives (JPEG/PNG bytes) with OpenCV, refuse what is not
an image or is absurdly large, and bring it to the model's size with the intrinsics updated to
match: scale to cover, then centre-crop (pixel centres at integer coordinates, as everywhere).
"""

from __future__ import annotations

import cv2
import numpy as np

MAX_IMAGE_BYTES = 20 * 1024 * 1024
MAX_IMAGE_PIXELS = 40_000_000  # ~ 8K × 5K
ASPECT_TOLERANCE = 1.1  # an image's W / H within this factor of its camera's
MAX_RESIZE_FACTOR = 8  # fit_to_model never makes an image more than 8× the model's pixels


class ImageError(ValueError):
    """Bytes that are not a usable image."""


class ImageTooLarge(ImageError):
    """An image over the byte or pixel limit."""


def decode_image(data: bytes, max_bytes: int = MAX_IMAGE_BYTES, max_pixels: int = MAX_IMAGE_PIXELS,
                 aspect: float | None = None) -> np.ndarray:
    """JPEG / PNG bytes → RGB uint8 [H, W, 3]. With `aspect` (the camera's W / H), an image whose
    aspect ratio is more than ASPECT_TOLERANCE away is refused, before it is decoded when its header
    says so (a 1 × 1,000,000 PNG would otherwise be resized to gigabytes)."""
    if not data:
        raise ImageError("empty image")
    if len(data) > max_bytes:
        raise ImageTooLarge(f"image of {len(data):,} bytes exceeds the limit of {max_bytes:,}")
    head = bytes(data[:8])
    if not (head.startswith(b"\xff\xd8\xff") or head.startswith(b"\x89PNG\r\n\x1a\n")):
        raise ImageError("not a JPEG or PNG image")
    size = declared_size(bytes(data))
    if size is not None:
        _check_size(size, max_pixels, aspect)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError("the image data is corrupt or truncated")
    _check_size((img.shape[1], img.shape[0]), max_pixels, aspect)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _check_size(size: tuple[int, int], max_pixels: int, aspect: float | None) -> None:
    w, h = size
    if w < 1 or h < 1:
        raise ImageError(f"image of {w}×{h} pixels")
    if w * h > max_pixels:
        raise ImageTooLarge(f"image of {w}×{h} pixels exceeds the limit of {max_pixels:,}")
    if aspect is not None and not 1 / ASPECT_TOLERANCE <= (w / h) / aspect <= ASPECT_TOLERANCE:
        raise ImageError(f"a {w}×{h} image; the camera's aspect ratio is {aspect:.3f} (W / H) and the image's must "
                         f"be within {100 * (ASPECT_TOLERANCE - 1):.0f} % of it")


def _cover(size: tuple[int, int], to: tuple[int, int]) -> tuple[int, int, int, int]:
    """(resized W, resized H, crop x0, crop y0) that cover `to` (W, H) from an image of `size`."""
    (w, h), (W, H) = size, to
    s = max(W / w, H / h)
    nw, nh = max(W, int(round(w * s))), max(H, int(round(h * s)))
    return nw, nh, (nw - W) // 2, (nh - H) // 2


def fitted_intrinsics(K: np.ndarray, size: tuple[int, int], to: tuple[int, int]) -> np.ndarray:
    """The intrinsics `fit_to_model` gives an image of `size` (W, H) fitted to `to`, without the image."""
    (w, h), (W, H) = size, to
    if np.isclose(max(W / w, H / h), 1.0) and (w, h) == (W, H):
        return np.asarray(K, dtype=np.float64)
    nw, nh, x0, y0 = _cover(size, to)
    sx, sy = nw / w, nh / h
    K = np.array(K, dtype=np.float64)
    return np.array([[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5 - x0],
                     [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5 - y0], [0.0, 0.0, 1.0]])


def fit_to_model(image: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Resize (to cover) and centre-crop `image` [H, W, 3] to `size` (W, H); returns the image and
    the intrinsics K [3, 3] of the result."""
    W, H = size
    h, w = image.shape[:2]
    s = max(W / w, H / h)
    if (w * s) * (h * s) > MAX_RESIZE_FACTOR * W * H:
        raise ImageError(f"a {w}×{h} image would be resized to {w * s:.0f}×{h * s:.0f} to cover the model's {W}×{H}; "
                         "its aspect ratio is too far from the model's")
    if not np.isclose(s, 1.0) or (w, h) != (W, H):
        nw, nh, x0, y0 = _cover((w, h), size)
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        image = cv2.resize(image, (nw, nh), interpolation=interp) if (nw, nh) != (w, h) else image
        image = image[y0:y0 + H, x0:x0 + W]
    return np.ascontiguousarray(image), fitted_intrinsics(K, (w, h), size)


def scale_intrinsics(K: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """K of a camera whose image is resized from `from_size` to `to_size` (W, H), pixel centres at integers."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    K = np.asarray(K, dtype=np.float64)
    return np.array([[K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5],
                     [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])


def encode_png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ImageError("could not encode PNG")
    return buf.tobytes()


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG IHDR or a JPEG SOF header, before decoding (decompression bombs)."""
    if data.startswith(b"\x89PNG") and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        seg = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + seg
    return None
