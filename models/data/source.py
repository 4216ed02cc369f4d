"""One entry point for every dataset source: `open_dataset(path, split)` picks the reader from
what the path holds (docs/DATASET.md), and `ModelInput` fits its frames to a model's cameras and
grid. Every reader has the same surface:

- `root`, `split`, `grid` (the grid of its label files), `camera_names`;
- `keys`: (scene, frame) pairs of the split, in order; `len(ds)`, `ds[i]`;
- `load(scene, frame, images=True) -> SwarmFrame`, `poses(scene, frame) -> SwarmPoses` (cameras and
  poses only), `split_of(scene)`, `scene_frames() -> {scene: frames}`; the real readers add
  `uav_names`, `image_paths(scene, frame)` and `boxes(scene, frame)` (annotated objects);
- `label_dir(scene, frame)`: where an Occ3D-style label folder of that frame lives, relative to the
  labels root (`<scene>/<sample token>` for nuScenes, `<scene>/frame_NNNN` for COLMAP).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid
from mcop_edge.runtime.images import fit_to_model, fitted_intrinsics

from .frame import FrameIndex, SwarmFrame
from .reader import DatasetError
from .resample import resample_labels


def detect_source(path: str | Path) -> str:
    """Which reader a path is for: `synth` (index.json), `colmap` (a dataset file or folder with
    "source": "colmap", or sparse/), `nuscenes` (v1.0-* table folders). DatasetError otherwise."""
    from .descriptor import descriptor_path, read_descriptor

    root = Path(path)
    if not root.exists():
        raise DatasetError(f"{root} does not exist")
    described = descriptor_path(root)
    if described is not None:
        return read_descriptor(described)["source"]
    if (root / "index.json").is_file():
        return "synth"
    if root.is_dir() and any(p.is_dir() and p.name.startswith("v1.0") for p in root.iterdir()):
        return "nuscenes"
    if (root / "sparse").is_dir() or (root / "cameras.txt").is_file() or (root / "cameras.bin").is_file():
        return "colmap"
    raise DatasetError(f"{root} holds no dataset mcop-edge reads: no index.json (make a benchmark with `mcop-edge "
                       "synth`), no v1.0-* nuScenes tables, no COLMAP model and no mcop-dataset.json "
                       "(docs/DATASET.md)")


def open_dataset(path: str | Path, split: str | None = None, fit: "ModelInput | None" = None):
    """The reader for `path` (any source), optionally of one split; with `fit`, frames come resized
    to the model's image size and resampled to its grid."""
    source = detect_source(path)
    if source == "synth":
        from .reader import SynthDataset

        ds = SynthDataset(path, split=split)
    elif source == "nuscenes":
        from .nuscenes import NuScenesDataset

        ds = NuScenesDataset(path, split=split)
    else:
        from .colmap import ColmapDataset

        ds = ColmapDataset(path, split=split)
    return ds if fit is None or fit.matches(ds) else FittedDataset(ds, fit)


def spread(keys: list, n: int | None) -> list:
    """Up to `n` of `keys` evenly spaced from the first to the last (all of them for None), so that a
    sample of a split's frames covers its scenes instead of the first two or three."""
    if n is None or n >= len(keys):
        return list(keys)
    return [keys[i] for i in np.linspace(0, len(keys) - 1, n).astype(int)]


@dataclass(frozen=True)
class ModelInput:
    """What a model takes: every camera's image size (W, H) and its output grid."""

    image_size: tuple[int, int]
    grid: EgoGrid

    @classmethod
    def of(cls, net_cfg) -> "ModelInput":
        return cls(tuple(net_cfg.image_size), net_cfg.output_grid)

    def matches(self, ds) -> bool:
        """True when `ds` already gives frames of this grid and image size (nothing to fit)."""
        return ds.grid == self.grid and getattr(ds, "image_size", None) == self.image_size

    def fit(self, f: SwarmFrame) -> SwarmFrame:
        """`f` with images resized (to cover, centre-cropped: what the daemon does to an upload) and
        labels resampled onto the model's grid."""
        K_, N = f.num_uavs, f.num_cameras
        W, H = self.image_size
        intr = f.intrinsics.copy()
        images = np.zeros((K_, N, 0, 0, 3), np.uint8) if f.images.shape[2] == 0 else \
            np.zeros((K_, N, H, W, 3), np.uint8)
        for k in range(K_):
            for c in range(N):
                if f.images.shape[2]:
                    images[k, c], intr[k, c] = fit_to_model(f.images[k, c], f.intrinsics[k, c], self.image_size)
                else:
                    intr[k, c] = fitted_intrinsics(f.intrinsics[k, c], tuple(f.image_size[k, c]), self.image_size)
        e2p = np.stack([np.stack([G.ego_to_pixel(intr[k, c], f.cam_from_ego[k, c]) for c in range(N)])
                        for k in range(K_)])
        labels = {}
        if f.grid != self.grid:
            masks = {"mask_camera": f.mask_camera, "mask_swarm": f.mask_swarm}
            if f.mask_lidar is not None:
                masks["mask_lidar"] = f.mask_lidar
            per_uav = [resample_labels(f.semantics[k], {n: m[k] for n, m in masks.items()}, f.grid, self.grid)
                       for k in range(K_)]
            labels = {"semantics": np.stack([s for s, _ in per_uav]),
                      **{n: np.stack([m[n] for _, m in per_uav]) for n in masks}}
        size = np.broadcast_to(np.array([W, H], np.int64), (K_, N, 2)).copy()
        return replace(f, grid=self.grid, images=images, image_size=size, intrinsics=intr, ego_to_pixel=e2p,
                       **labels)


class FittedDataset(FrameIndex):
    """A reader whose frames come fitted to a model (`ModelInput.fit`); the rest passes through."""

    def __init__(self, ds, fit: ModelInput) -> None:
        self.ds, self.fitting = ds, fit
        self.root, self.split, self.camera_names, self.keys = ds.root, ds.split, ds.camera_names, ds.keys
        self.uav_names = getattr(ds, "uav_names", None)  # the real readers' UAV folder names
        self.grid, self.image_size = fit.grid, fit.image_size


    def load(self, scene: str, frame: int, images: bool = True) -> SwarmFrame:
        return self.fitting.fit(self.ds.load(scene, frame, images))

    def split_of(self, scene: str) -> str:
        return self.ds.split_of(scene)

    def scene_frames(self) -> dict[str, int]:
        return self.ds.scene_frames()
