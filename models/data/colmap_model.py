"""COLMAP sparse models, text and binary: cameras, images and points3D, read with the standard
library and numpy. The layouts are COLMAP's (`colmap model_converter` writes both):

- cameras: id, model, width, height, params (cameras.bin: uint64 count; per camera int32 id,
  int32 model id, uint64 width, uint64 height, float64 params[n(model)]);
- images: id, qvec (w, x, y, z), tvec, camera id, name, 2-D points (images.bin: uint64 count; per
  image int32 id, float64 qvec[4], float64 tvec[3], int32 camera id, NUL-terminated name, uint64
  n, n × (float64 x, float64 y, int64 point3D id)); `qvec, tvec` map world to camera;
- points3D: id, xyz, rgb, error, track (points3D.bin: uint64 count; per point uint64 id, float64
  xyz[3], uint8 rgb[3], float64 error, uint64 n, n × (int32 image id, int32 point2D index)).
All little-endian.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .reader import DatasetError

# model id → (name, number of params)
CAMERA_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                 4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
                 8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12)}
MODEL_PARAMS = {name: n for name, n in CAMERA_MODELS.values()}


@dataclass(frozen=True)
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def K(self, where: Path) -> np.ndarray:
        """Pinhole K [3, 3] with pixel centres at integers (COLMAP puts them at +0.5). DatasetError
        for models with distortion: undistort first (`colmap image_undistorter`)."""
        if self.model == "PINHOLE":
            fx, fy, cx, cy = self.params
        elif self.model == "SIMPLE_PINHOLE":
            fx, cx, cy = self.params
            fy = fx
        else:
            raise DatasetError(f"{where}: camera {self.id} is {self.model}, which has lens distortion; undistort the "
                               "images with `colmap image_undistorter` and read the PINHOLE model it writes")
        return np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Image:
    id: int
    qvec: tuple[float, float, float, float]  # cam_from_world rotation (w, x, y, z)
    tvec: tuple[float, float, float]  # cam_from_world translation
    camera_id: int
    name: str


def model_files(folder: Path) -> tuple[str, Path]:
    """("txt" | "bin", folder) of the model in `folder`; DatasetError naming what is missing."""
    for ext in ("bin", "txt"):
        if all((folder / f"{n}.{ext}").is_file() for n in ("cameras", "images")):
            return ext, folder
    raise DatasetError(f"{folder} holds no COLMAP model (cameras and images .bin or .txt)")


def _text_rows(path: Path):
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    for n, line in enumerate(lines, 1):
        if line.strip() and not line.startswith("#"):
            yield n, line.split()


def read_cameras(folder: Path) -> dict[int, Camera]:
    ext, folder = model_files(folder)
    path = folder / f"cameras.{ext}"
    out = {}
    if ext == "txt":
        for n, f in _text_rows(path):
            try:
                cam = Camera(int(f[0]), f[1], int(f[2]), int(f[3]), tuple(float(v) for v in f[4:]))
            except (IndexError, ValueError):
                raise DatasetError(f"{path}:{n}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS…") from None
            if MODEL_PARAMS.get(cam.model) != len(cam.params):
                raise DatasetError(f"{path}:{n}: model {cam.model} with {len(cam.params)} params")
            out[cam.id] = cam
        return out
    with _Reader(path) as r:
        for _ in range(r.unpack("<Q")[0]):
            cid, mid, w, h = r.unpack("<iiQQ")
            if mid not in CAMERA_MODELS:
                raise DatasetError(f"{path}: camera {cid} has unknown model id {mid}")
            name, n = CAMERA_MODELS[mid]
            out[cid] = Camera(cid, name, w, h, r.unpack(f"<{n}d"))
    return out


def read_images(folder: Path) -> dict[int, Image]:
    ext, folder = model_files(folder)
    path = folder / f"images.{ext}"
    out = {}
    if ext == "txt":
        try:
            lines = path.read_text().splitlines()
        except (OSError, UnicodeDecodeError) as e:
            raise DatasetError(f"cannot read {path}: {e}") from None
        body = [(n, line) for n, line in enumerate(lines, 1) if not line.startswith("#")]
        for (n, line), _points in zip(body[0::2], body[1::2] + [(0, "")] * (len(body) % 2)):
            f = line.split()
            try:
                img = Image(int(f[0]), tuple(float(v) for v in f[1:5]), tuple(float(v) for v in f[5:8]), int(f[8]),
                            " ".join(f[9:]))
            except (IndexError, ValueError):
                raise DatasetError(f"{path}:{n}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, then a "
                                   "line of 2-D points") from None
            if not img.name:
                raise DatasetError(f"{path}:{n}: image {img.id} has no name")
            out[img.id] = img
        return out
    with _Reader(path) as r:
        for _ in range(r.unpack("<Q")[0]):
            iid, = r.unpack("<i")
            q, t = r.unpack("<4d"), r.unpack("<3d")
            cid, = r.unpack("<i")
            name = r.cstring()
            r.skip(r.unpack("<Q")[0] * 24)
            out[iid] = Image(iid, q, t, cid, name)
    return out


def read_points3d(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """xyz float64 [P, 3] and rgb uint8 [P, 3] of the model's points (empty when it has no points3D)."""
    ext, folder = model_files(folder)
    path = folder / f"points3D.{ext}"
    if not path.is_file():
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    xyz, rgb = [], []
    if ext == "txt":
        for n, f in _text_rows(path):
            try:
                xyz.append([float(v) for v in f[1:4]])
                rgb.append([int(v) for v in f[4:7]])
            except (IndexError, ValueError):
                raise DatasetError(f"{path}:{n}: expected POINT3D_ID X Y Z R G B ERROR TRACK…") from None
    else:
        with _Reader(path) as r:
            for _ in range(r.unpack("<Q")[0]):
                _pid, x, y, z, cr, cg, cb, _err, n = r.unpack("<Q3d3BdQ")
                xyz.append([x, y, z])
                rgb.append([cr, cg, cb])
                r.skip(n * 8)
    return np.array(xyz, np.float64).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3)


class _Reader:
    """Little-endian records of a binary model file; DatasetError naming it when it ends early."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> "_Reader":
        try:
            self.data = self.path.read_bytes()
        except OSError as e:
            raise DatasetError(f"cannot read {self.path}: {e}") from None
        self.pos = 0
        return self

    def __exit__(self, *exc) -> None:
        self.data = b""

    def unpack(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise DatasetError(f"{self.path} ends early at byte {self.pos} (truncated or not a COLMAP model)")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def skip(self, n: int) -> None:
        if self.pos + n > len(self.data):
            raise DatasetError(f"{self.path} ends early at byte {self.pos} (truncated or not a COLMAP model)")
        self.pos += n

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise DatasetError(f"{self.path}: an image name has no terminating NUL at byte {self.pos}")
        s = self.data[self.pos:end].decode("utf-8", "replace")
        self.pos = end + 1
        return s
