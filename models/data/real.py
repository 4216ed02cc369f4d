"""What the readers of real datasets (nuScenes format, COLMAP) share: splits, the Occ3D-style labels
beside them, images from files, and `SwarmFrame`s built from each reader's `poses()`."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime import geometry as G

from .descriptor import label_map_from, parse_grid, read_descriptor, descriptor_path
from .frame import FrameIndex, SwarmFrame, SwarmPoses, swarm_frame
from .occ3d import label_file, labels_grid, read_labels, swarm_mask
from .reader import SPLITS, DatasetError


def dataset_root(path: str | Path) -> tuple[Path, dict]:
    """(dataset folder, descriptor dict or {}) of a folder or of a descriptor file."""
    p = Path(path)
    described = descriptor_path(p)
    if described is None:
        return p, {"_dir": p}
    d = read_descriptor(described)
    return Path(d["_dir"]) / d.get("root", "."), d


def ego_pose(world_from_body: np.ndarray, ground_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(world_from_ego [4, 4], position [3], attitude [3], altitude) of a UAV body pose: the ego frame
    sits on the ground (z = ground_z) below the body, turned by the body's yaw."""
    position = world_from_body[:3, 3].copy()
    yaw, pitch, roll = G.attitude_of(world_from_body)
    w_e = G.world_from_ego(position, yaw)
    w_e[2, 3] = ground_z
    return w_e, position, np.array([yaw, pitch, roll]), float(position[2] - ground_z)


def read_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 [H, W, 3] of an image file that must be `size` (W, H)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise DatasetError(f"{path} is {img.shape[1]}×{img.shape[0]}, its calibration says {size[0]}×{size[1]}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class RealDataset(FrameIndex):
    """Base of the real readers. A subclass sets `root`, `camera_names`, `uav_names`, the scene list
    `self._frames` {scene: frames} and `self._split` {scene: split}, and implements `poses`,
    `image_paths` and `label_dir`; then calls `_finish(split, default_voxel)`."""

    root: Path
    descriptor: dict
    camera_names: tuple[str, ...]
    uav_names: tuple[str, ...]
    _frames: dict[str, int]
    _split: dict[str, str]

    def _finish(self, split: str | None, default_voxel: float | None) -> None:
        if split is not None and split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; choose one of {SPLITS}")
        self.split = split
        d = self.descriptor
        self.labels_root = self.root / d.get("labels", "gts")
        self.label_map = label_map_from(d)
        if "grid" in d:
            self.grid = parse_grid(d["grid"], d["_dir"])
        else:
            self.grid = labels_grid(self.labels_root, default_voxel)
        self.keys = [(s, f) for s, n in self._frames.items() if split in (None, self._split[s]) for f in range(n)]

    def split_of(self, scene: str) -> str:
        return self._split[scene]

    def scene_frames(self) -> dict[str, int]:
        return dict(self._frames)


    def _check_frame(self, scene: str, frame: int) -> None:
        if scene not in self._frames:
            raise DatasetError(f"no scene {scene!r} in {self.root}")
        if not 0 <= frame < self._frames[scene]:
            raise DatasetError(f"scene {scene} has frames 0..{self._frames[scene] - 1}, not {frame}")

    def poses(self, scene: str, frame: int) -> SwarmPoses:
        raise NotImplementedError

    def image_paths(self, scene: str, frame: int) -> list[list[Path]]:
        raise NotImplementedError

    def boxes(self, scene: str, frame: int) -> list:
        """Annotated objects of the frame (`frame.Box`); none unless the format has them."""
        return []

    def label_dir(self, scene: str, frame: int) -> str:
        raise NotImplementedError

    def load(self, scene: str, frame: int, images: bool = True) -> SwarmFrame:
        """The swarm at `frame` of `scene`, with its labels from the label folder."""
        poses = self.poses(scene, frame)
        if self.grid is None:
            raise DatasetError(f"{self.root} has no labels yet (no {self.labels_root}); make them with "
                               "`mcop-edge annotate` (docs/DATASET.md)")
        per_uav = [read_labels(label_file(self.labels_root, self.label_dir(scene, frame), uav), self.grid,
                               self.label_map) for uav in poses.uav_names]
        labels = {k: np.stack([u[k] for u in per_uav]) for k in ("semantics", "mask_camera")}
        if all("mask_swarm" in u for u in per_uav):
            labels["mask_swarm"] = np.stack([u["mask_swarm"] for u in per_uav])
        else:
            labels["mask_swarm"] = swarm_mask(labels["mask_camera"], poses.world_from_ego, self.grid)
        if all("mask_lidar" in u for u in per_uav):
            labels["mask_lidar"] = np.stack([u["mask_lidar"] for u in per_uav])
        pixels = None
        if images:
            if len({tuple(s) for s in poses.image_size.reshape(-1, 2).tolist()}) > 1:
                raise DatasetError(f"{self.root}: the cameras of {scene} frame {frame} differ in size "
                                   f"({sorted({tuple(s) for s in poses.image_size.reshape(-1, 2).tolist()})}); "
                                   "a swarm frame needs one image size")
            paths = self.image_paths(scene, frame)
            pixels = np.stack([np.stack([read_image(p, tuple(poses.image_size[k, c])) for c, p in enumerate(row)])
                               for k, row in enumerate(paths)])
        return swarm_frame(poses, self.grid, pixels, labels)
