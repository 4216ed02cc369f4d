"""Reader of the synthetic benchmark written by `mcop-edge synth` (format: docs/DATASET.md)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from mcop_edge.runtime.grid import EgoGrid

from .frame import FrameIndex, SwarmFrame, SwarmPoses
from .synth import GENERATOR_NAME, GENERATOR_VERSION

SPLITS = ("train", "val", "test")


class DatasetError(ValueError):
    """A benchmark folder that is missing, of another version, or damaged; the message says which."""


class SynthDataset(FrameIndex):
    """Frames of a generated benchmark, optionally of one split; `ds[i]` is a `SwarmFrame`."""

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        self.root = Path(root)
        index_path = self.root / "index.json"
        if not index_path.is_file():
            raise DatasetError(f"{self.root} holds no benchmark (no index.json); make one with `mcop-edge synth`")
        try:
            self.index = json.loads(index_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{index_path} is not valid JSON: {e}") from None
        if self.index.get("generator") != GENERATOR_NAME:
            raise DatasetError(f"{index_path} was not written by {GENERATOR_NAME}")
        major = str(self.index.get("version", "")).split(".")[0]
        if major != GENERATOR_VERSION.split(".")[0]:
            raise DatasetError(f"{index_path} has format version {self.index.get('version')!r}; this reader "
                               f"reads {GENERATOR_VERSION}: regenerate it with `mcop-edge synth`")
        if split is not None and split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; choose one of {SPLITS}")
        self.split = split
        g = self.index["grid"]
        self.grid = EgoGrid(tuple(g["shape"]), tuple(g["voxel_size"]))
        self.camera_names = tuple(self.index["cameras"])
        self.keys = [(s["name"], f) for s in self.index["scenes"] if split in (None, s["split"])
                     for f in range(s["frames"])]
        self._uavs = {s["name"]: s["uavs"] for s in self.index["scenes"]}
        self._split = {s["name"]: s["split"] for s in self.index["scenes"]}
        self._frames = {s["name"]: s["frames"] for s in self.index["scenes"]}
        size = self.index.get("image_size")
        self.image_size = tuple(size) if size else None

    def scene_frames(self) -> dict[str, int]:
        """{scene: number of frames}, in index order."""
        return dict(self._frames)

    def label_dir(self, scene: str, frame: int) -> str:
        """Where `mcop-edge annotate` writes this frame's labels, relative to its output folder."""
        return f"{scene}/frame_{frame:03d}"

    def poses(self, scene: str, frame: int) -> SwarmPoses:
        """The cameras and poses of every UAV at `frame`, from the meta.json files alone."""
        f = self.load(scene, frame, images=False, labels=False)
        return SwarmPoses(scene=scene, frame=frame, timestamp_us=f.timestamp_us,
                          uav_names=tuple(f"uav_{k}" for k in range(f.num_uavs)), camera_names=f.camera_names,
                          image_size=f.image_size, intrinsics=f.intrinsics, cam_from_ego=f.cam_from_ego,
                          world_from_ego=f.world_from_ego, position=f.position, attitude=f.attitude,
                          altitude=f.altitude)

    def split_of(self, scene: str) -> str:
        """The split (train, val or test) that `scene` belongs to."""
        return self._split[scene]


    def load(self, scene: str, frame: int, images: bool = True, labels: bool = True) -> SwarmFrame:
        """All UAVs of `scene` at `frame`; with images=False the images array is empty [K, N, 0, 0, 3],
        with labels=False the label arrays are [K, 0, 0, 0]."""
        if scene not in self._uavs:
            raise DatasetError(f"no scene {scene!r} in {self.root}")
        if not 0 <= frame < self._frames[scene]:
            raise DatasetError(f"scene {scene} has frames 0..{self._frames[scene] - 1}, not {frame}")
        per_uav = [self._load_uav(self.root / "scenes" / scene / f"frame_{frame:03d}" / f"uav_{k}", images, labels)
                   for k in range(self._uavs[scene])]
        stack = {key: np.stack([u[key] for u in per_uav]) for key in per_uav[0] if key != "timestamp_us"}
        return SwarmFrame(scene=scene, frame=frame, timestamp_us=per_uav[0]["timestamp_us"], grid=self.grid,
                          camera_names=self.camera_names, **stack)

    def _load_uav(self, udir: Path, with_images: bool, with_labels: bool = True) -> dict:
        meta_path = udir / "meta.json"
        if not meta_path.is_file():
            raise DatasetError(f"missing {meta_path}")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{meta_path} is not valid JSON: {e}") from None
        images = []
        for cam in meta["cameras"]:
            if not with_images:
                images.append(np.zeros((0, 0, 3), np.uint8))
                continue
            path = udir / cam["image"]
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise DatasetError(f"cannot read image {path}")
            images.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        if not with_labels:
            labels = {"semantics": np.zeros((0, 0, 0), np.uint8), "mask_camera": np.zeros((0, 0, 0), bool),
                      "mask_swarm": np.zeros((0, 0, 0), bool)}
        else:
            labels = self._labels(udir)
        pose = meta["pose"]
        return {
            "timestamp_us": int(meta["timestamp_us"]),
            "images": np.stack(images),
            "image_size": np.array([[c["width"], c["height"]] for c in meta["cameras"]], np.int64),
            "intrinsics": np.array([c["intrinsics"] for c in meta["cameras"]]),
            "cam_from_ego": np.array([c["cam_from_ego"] for c in meta["cameras"]]),
            "ego_to_pixel": np.array([c["ego_to_pixel"] for c in meta["cameras"]]),
            "world_from_ego": np.array(meta["world_from_ego"]),
            "position": np.array(pose["position"]),
            "attitude": np.array([pose["yaw"], pose["pitch"], pose["roll"]]),
            "altitude": np.float64(meta["altitude"]),
            **labels,
        }

    def _labels(self, udir: Path) -> dict[str, np.ndarray]:
        try:
            with np.load(udir / "labels.npz") as z:
                labels = {k: z[k] for k in ("semantics", "mask_camera", "mask_swarm")}
        except (OSError, KeyError, ValueError) as e:
            raise DatasetError(f"cannot read {udir / 'labels.npz'}: {e}") from None
        for k, a in labels.items():
            if a.shape != self.grid.shape:
                raise DatasetError(f"{udir / 'labels.npz'}: {k} has shape {a.shape}, index says {self.grid.shape}")
        return labels
