"""Occ3D-style occupancy labels beside a real dataset (docs/DATASET.md):
`<labels>/<scene>/<frame>/<uav>/labels.npz` with `semantics` [X, Y, Z] (source class ids, mapped to
ours by a `LabelMap`), `mask_camera` and, where present, `mask_lidar` and `mask_swarm`. Occ3D has
no `mask_swarm`; without one it is the union of the swarm's `mask_camera`, carried across the UAVs'
ego frames (`swarm_mask`). `<labels>/grid.json` names the grid the files are on."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid

from .descriptor import LabelMap, parse_grid, read_json
from .reader import DatasetError

GRID_FILE = "grid.json"


def label_file(labels_root: Path, label_dir: str, uav: str) -> Path:
    return labels_root / label_dir / uav / "labels.npz"


def labels_grid(labels_root: Path, default_voxel: float | None) -> EgoGrid | None:
    """The grid of a label folder: grid.json, else the shape of the first labels.npz with the layout's
    voxel size; None when there are no labels yet."""
    path = labels_root / GRID_FILE
    if path.is_file():
        return parse_grid(read_json(path, "label grid"), path)
    first = next(iter(sorted(labels_root.glob("*/*/*/labels.npz"))), None) if labels_root.is_dir() else None
    if first is None:
        return None
    if default_voxel is None:
        raise DatasetError(f"{labels_root} has no {GRID_FILE}, and this layout has no default voxel size: write "
                           "{\"shape\": [X, Y, Z], \"voxel_size\": [x, y, z]} there")
    try:
        with np.load(first) as z:
            shape = z["semantics"].shape
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise DatasetError(f"cannot read {first}: {e}") from None
    if len(shape) != 3:
        raise DatasetError(f"{first}: semantics must be [X, Y, Z], got shape {shape}")
    return EgoGrid(tuple(int(n) for n in shape), (default_voxel,) * 3)


def read_labels(path: Path, grid: EgoGrid, label_map: LabelMap) -> dict[str, np.ndarray]:
    """semantics (our ids) and the masks of one UAV-frame; DatasetError naming the file when it is
    missing, damaged, of the wrong shape or has unmapped classes."""
    if not path.is_file():
        raise DatasetError(f"missing label file {path} (label it with `mcop-edge annotate`, docs/DATASET.md)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in ("semantics", "mask_camera", "mask_lidar", "mask_swarm") if k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise DatasetError(f"cannot read {path}: {e}") from None
    for key in ("semantics", "mask_camera"):
        if key not in arrays:
            raise DatasetError(f"{path} has no {key!r} (it has {sorted(arrays)})")
    for key, a in arrays.items():
        if a.shape != grid.shape:
            raise DatasetError(f"{path}: {key} has shape {a.shape}, the label grid is {grid.shape}")
    out = {"semantics": label_map.apply(arrays["semantics"], path)}
    for key in ("mask_camera", "mask_lidar", "mask_swarm"):
        if key in arrays:
            out[key] = arrays[key].astype(bool)
    return out


def swarm_mask(mask_camera: np.ndarray, world_from_ego: np.ndarray, grid: EgoGrid) -> np.ndarray:
    """bool [K, X, Y, Z]: voxel k is set when the centre of UAV k's voxel falls in a voxel that UAV j
    (any j, k itself included) observes, each mask_camera [K, X, Y, Z] on its own ego frame [K, 4, 4]."""
    K = mask_camera.shape[0]
    centres = grid.centers().reshape(-1, 3)
    out = mask_camera.reshape(K, -1).copy()
    for k in range(K):
        world = G.transform_points(world_from_ego[k], centres)
        for j in range(K):
            if j == k:
                continue
            idx, inside = grid.index_of(G.transform_points(G.invert_rigid(world_from_ego[j]), world))
            hit = np.zeros(len(centres), bool)
            hit[inside] = mask_camera[j][tuple(idx[inside].T)]
            out[k] |= hit
    return out.reshape(mask_camera.shape)
