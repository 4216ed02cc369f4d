"""What `mcop-edge profile` feeds the graphs: one swarm frame as it reaches the UAVs (encoded
images, camera mounts, poses), from a benchmark folder (read as files: no torch, no models/) or,
on a board without one, made up from the model's manifest (a textured image, a rig looking at the
grid, peers on a ring around the ego).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.images import scale_intrinsics


class InputError(ValueError):
    """A benchmark folder, scene or frame that cannot feed the profile."""


@dataclass(frozen=True)
class UavInput:
    jpegs: tuple[bytes, ...]  # one image per camera, encoded as it arrives
    intrinsics: tuple[np.ndarray, ...]  # K [3, 3] of each encoded image
    cam_from_ego: np.ndarray  # [N, 4, 4]
    world_from_ego: np.ndarray  # [4, 4]
    altitude: float

    @property
    def position(self) -> tuple[float, float, float]:
        """The UAV in the world frame (ENU m): the ego frame's origin lies on the ground below it."""
        x, y = self.world_from_ego[:2, 3]
        return float(x), float(y), float(self.world_from_ego[2, 3] + self.altitude)

    @property
    def yaw(self) -> float:
        return math.atan2(self.world_from_ego[1, 0], self.world_from_ego[0, 0])


@dataclass(frozen=True)
class SwarmInput:
    source: str  # what the frame is, for the report
    uavs: tuple[UavInput, ...]  # the ego first, then its peers
    timestamp_us: int


def read_index(root: str | Path) -> dict:
    """A benchmark folder's index.json; InputError when it is not one."""
    try:
        index = json.loads((Path(root) / "index.json").read_text())
        index["scenes"][0]["name"]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
        raise InputError(f"{root} is not a benchmark folder of `mcop-edge synth` ({e})") from None
    return index


def first_val_scene(index: dict) -> str:
    """The scene the profile, the load benchmark and the demo play by default."""
    return next((s["name"] for s in index["scenes"] if s.get("split") == "val"), index["scenes"][0]["name"])


def benchmark_input(root: str | Path, uavs: int, scene: str | None = None, frame: int = 0,
                    camera_size: tuple[int, int] | None = None) -> SwarmInput:
    """`uavs` UAVs of one benchmark frame (default: the first validation scene, frame 0)."""
    root = Path(root)
    index = read_index(root)
    scenes = {s["name"]: s for s in index["scenes"]}
    scene = scene or first_val_scene(index)
    if scene not in scenes:
        raise InputError(f"no scene {scene!r} in {root}")
    if not 0 <= frame < scenes[scene]["frames"]:
        raise InputError(f"{scene} has frames 0..{scenes[scene]['frames'] - 1}, not {frame}")
    if uavs > scenes[scene]["uavs"]:
        raise InputError(f"{scene} has {scenes[scene]['uavs']} UAVs; {uavs} asked for (--peers is at most "
                         f"{scenes[scene]['uavs'] - 1})")
    out, stamp = [], 0
    for k in range(uavs):
        udir = root / "scenes" / scene / f"frame_{frame:03d}" / f"uav_{k}"
        try:
            meta = json.loads((udir / "meta.json").read_text())
            jpegs = tuple((udir / c["image"]).read_bytes() for c in meta["cameras"])
            Ks = tuple(np.array(c["intrinsics"], dtype=np.float64) for c in meta["cameras"])
            cam_from_ego = np.array([c["cam_from_ego"] for c in meta["cameras"]], dtype=np.float64)
        except (OSError, ValueError, KeyError) as e:
            raise InputError(f"cannot read {udir}: {e}") from None
        if camera_size:
            jpegs, Ks = zip(*(_resized(j, K, camera_size) for j, K in zip(jpegs, Ks)))
        out.append(UavInput(jpegs, Ks, cam_from_ego, np.array(meta["world_from_ego"], dtype=np.float64),
                            float(meta["altitude"])))
        stamp = int(meta["timestamp_us"])
    return SwarmInput(f"benchmark {root.name}/{scene} frame {frame}", tuple(out), stamp)


def synthetic_input(image_size: tuple[int, int], cameras: int, uavs: int,
                    camera_size: tuple[int, int] | None = None, seed: int = 0) -> SwarmInput:
    """`uavs` UAVs at 55 m, the ego at the origin and its peers on a 30 m ring, each with `cameras`
    cameras spread in yaw and pitched 50° down; images (W, H) of smoothed noise."""
    W, H = camera_size or image_size
    K = G.intrinsics(W, H, math.radians(90.0))
    rng = np.random.default_rng(seed)
    N = cameras
    out = []
    for k in range(uavs):
        angle = 2 * math.pi * (k - 1) / max(uavs - 1, 1)
        position = np.zeros(3) if k == 0 else np.array([30 * math.cos(angle), 30 * math.sin(angle), 0.0])
        cams = [G.invert_rigid(G.rigid(G.camera_mount(2 * math.pi * i / N, math.radians(50.0)),
                                       np.array([0.0, 0.0, 55.0]))) for i in range(N)]
        jpegs = tuple(_jpeg(_texture(rng, W, H)) for _ in range(N))
        out.append(UavInput(jpegs, tuple(K for _ in range(N)), np.array(cams),
                            G.world_from_ego(position, angle + math.pi), 55.0))
    return SwarmInput(f"synthetic ({uavs} UAVs, {W}×{H})", tuple(out), 1_000_000)


def _texture(rng: np.random.Generator, W: int, H: int) -> np.ndarray:
    small = rng.integers(0, 256, (max(H // 8, 2), max(W // 8, 2), 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR), (5, 5), 0)


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise InputError("OpenCV cannot encode a JPEG")
    return data.tobytes()


def _resized(jpeg: bytes, K: np.ndarray, size: tuple[int, int]) -> tuple[bytes, np.ndarray]:
    """The image re-encoded at a camera's native `size` (W, H), and its intrinsics at that size."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("a benchmark image does not decode")
    big = cv2.resize(img, size, interpolation=cv2.INTER_LINEAR)
    ok, data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    if not ok:
        raise InputError("OpenCV cannot encode a JPEG")
    return data.tobytes(), scale_intrinsics(K, (img.shape[1], img.shape[0]), size)
