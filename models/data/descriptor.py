"""What a real dataset's files do not say by themselves, from an optional `mcop-dataset.json`
(docs/DATASET.md): which cameras make which UAV (a layout), how source classes map to ours, the
label grid, the splits, the ground height, and for COLMAP the metric alignment and the flights.

Two layouts are built in, from the datasets' papers:
- `air-co-pred`: four UAVs `UAV_1` … `UAV_4`, one 1600 × 900 camera each; the first 170 scenes
  (in scene.json order) are train, the other 30 val;
- `uav3d`: five UAVs, cameras `CAMERA_{FRONT,LEFT,BACK,RIGHT,BOTTOM}_id_{0..4}`, 800 × 450; of
  `v1.0-trainval` the first 700 scenes are train and the rest (150) val, `v1.0-test` is test.
A `splits.json` beside the tables, or `splits` in the descriptor, overrides the rule.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcop_edge.runtime.classes import CLASS_NAMES, NUM_CLASSES
from mcop_edge.runtime.grid import EgoGrid

from .reader import SPLITS, DatasetError

DESCRIPTOR = "mcop-dataset.json"
SOURCES = ("nuscenes", "colmap")


@dataclass(frozen=True)
class Layout:
    """Cameras of each UAV: uavs[k] = (UAV name, ((our camera name, source channel), …))."""

    name: str
    uavs: tuple[tuple[str, tuple[tuple[str, str], ...]], ...]
    image_size: tuple[int, int] | None = None  # (W, H) every camera must have; None: any
    train_scenes: int | None = None  # split rule: the first n scenes of the train/val version are train …
    val_scenes: int | None = None  # … the next n val (None: all the rest)
    test_versions: tuple[str, ...] = ()  # table versions whose scenes are all test

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.uavs[0][1])

    @property
    def channels(self) -> set[str]:
        return {ch for _, cams in self.uavs for _, ch in cams}


_FIVE = ("front", "left", "back", "right", "bottom")
LAYOUTS = {
    "air-co-pred": Layout("air-co-pred", tuple((f"UAV_{k}", (("front", f"UAV_{k}"),)) for k in range(1, 5)),
                          image_size=(1600, 900), train_scenes=170),
    "uav3d": Layout("uav3d", tuple((f"uav_{k}", tuple((c, f"CAMERA_{c.upper()}_id_{k}") for c in _FIVE))
                                   for k in range(5)),
                    image_size=(800, 450), train_scenes=700, test_versions=("v1.0-test",)),
}


def layout_for_channels(channels: set[str], where: Path) -> Layout:
    """The built-in layout whose channels a dataset's sensor table has; DatasetError otherwise."""
    for layout in LAYOUTS.values():
        if layout.channels <= channels:
            return layout
    if any(re.fullmatch(r"UAV_\d+", c) for c in channels) or any(re.fullmatch(r"CAMERA_\w+_id_\d+", c)
                                                                 for c in channels):
        missing = {name: sorted(lay.channels - channels) for name, lay in LAYOUTS.items()}
        raise DatasetError(f"{where}: the camera channels {sorted(channels)} lack some of a built-in layout's "
                           f"({missing}); give the layout in {DESCRIPTOR}")
    raise DatasetError(f"{where}: unknown camera channels {sorted(channels)[:8]}; name which cameras make which UAV "
                       f"with a \"layout\" in {DESCRIPTOR} (docs/DATASET.md)")


def parse_layout(obj, where: Path) -> Layout:
    """A layout from a descriptor: a built-in name, or {"name", "uavs": {uav: {camera: channel}},
    "image_size": [W, H], "train_scenes", "val_scenes", "test_versions"}."""
    if isinstance(obj, str):
        if obj not in LAYOUTS:
            raise DatasetError(f"{where}: unknown layout {obj!r}; built in: {', '.join(LAYOUTS)}")
        return LAYOUTS[obj]
    if not isinstance(obj, dict) or not isinstance(obj.get("uavs"), dict) or not obj["uavs"]:
        raise DatasetError(f"{where}: \"layout\" must be a built-in name or an object with \"uavs\": "
                           "{uav: {camera: channel}}")
    uavs = []
    for uav, cams in obj["uavs"].items():
        if not isinstance(cams, dict) or not cams or not all(isinstance(v, str) for v in cams.values()):
            raise DatasetError(f"{where}: layout UAV {uav!r} must map camera names to channel names")
        uavs.append((str(uav), tuple((str(c), ch) for c, ch in cams.items())))
    names = {tuple(c for c, _ in cams) for _, cams in uavs}
    if len(names) != 1:
        raise DatasetError(f"{where}: every UAV of the layout must have the same camera names, got {sorted(names)}")
    size = obj.get("image_size")
    if size is not None and (not isinstance(size, list) or len(size) != 2 or not all(isinstance(v, int) and v > 0
                                                                                      for v in size)):
        raise DatasetError(f"{where}: layout image_size must be [width, height], got {size!r}")
    return Layout(str(obj.get("name", "custom")), tuple(uavs), tuple(size) if size else None,
                  obj.get("train_scenes"), obj.get("val_scenes"), tuple(obj.get("test_versions", ())))


def descriptor_path(root: Path) -> Path | None:
    """The descriptor of a dataset: `root` itself when it is a .json file, else root/mcop-dataset.json."""
    if root.is_file() and root.suffix == ".json":
        return root
    p = root / DESCRIPTOR
    return p if p.is_file() else None


def read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"missing {what}: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path} is not a readable JSON {what}: {e}") from None


def read_descriptor(path: Path) -> dict:
    d = read_json(path, "dataset descriptor")
    if not isinstance(d, dict) or d.get("source") not in SOURCES:
        raise DatasetError(f"{path}: \"source\" must be one of {SOURCES}, got {d.get('source') if isinstance(d, dict) else d!r}")
    d["_dir"] = path.parent
    return d


def parse_grid(obj, where: Path) -> EgoGrid:
    try:
        return EgoGrid(tuple(int(v) for v in obj["shape"]), tuple(float(v) for v in obj["voxel_size"]))
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{where}: a grid is {{\"shape\": [X, Y, Z], \"voxel_size\": [x, y, z]}}: {e}") from None


@dataclass(frozen=True)
class LabelMap:
    """Source class id → our class id (docs/ARCHITECTURE.md §2), as a lookup table."""

    table: np.ndarray  # uint8 [256]; 255 where the source id is not mapped
    where: str

    @classmethod
    def identity(cls) -> "LabelMap":
        t = np.full(256, 255, np.uint8)
        t[:NUM_CLASSES] = np.arange(NUM_CLASSES)
        return cls(t, "our seven classes (no label_map given)")

    @classmethod
    def parse(cls, obj, where: Path) -> "LabelMap":
        """From {"source id": "our class name", …}, e.g. {"0": "others", "17": "free"}."""
        if not isinstance(obj, dict) or not obj:
            raise DatasetError(f"{where}: a label_map maps source class ids to one of {CLASS_NAMES}")
        t = np.full(256, 255, np.uint8)
        for key, name in obj.items():
            try:
                src = int(key)
            except ValueError:
                src = -1
            if not 0 <= src < 255:
                raise DatasetError(f"{where}: label_map key {key!r} is not a class id 0..254")
            if name not in CLASS_NAMES:
                raise DatasetError(f"{where}: label_map maps {key} to {name!r}; choose one of {CLASS_NAMES}")
            t[src] = CLASS_NAMES.index(name)
        return cls(t, str(where))

    def apply(self, labels: np.ndarray, path: Path) -> np.ndarray:
        if labels.dtype.kind not in "iu" or labels.min(initial=0) < 0 or labels.max(initial=0) > 254:
            raise DatasetError(f"{path}: semantics must be integer class ids 0..254, got {labels.dtype} "
                               f"{labels.min(initial=0)}..{labels.max(initial=0)}")
        out = self.table[labels.astype(np.int64)]
        if (out == 255).any():
            unmapped = sorted(set(np.unique(labels[out == 255]).tolist()))
            raise DatasetError(f"{path}: class ids {unmapped[:10]} are not in {self.where}; map them in a label_map")
        return out


def label_map_from(d: dict) -> LabelMap:
    obj = d.get("label_map")
    if obj is None:
        return LabelMap.identity()
    if isinstance(obj, str):
        path = d["_dir"] / obj
        return LabelMap.parse(read_json(path, "label map"), path)
    return LabelMap.parse(obj, d["_dir"] / DESCRIPTOR)


def explicit_splits(d: dict, root: Path) -> dict[str, str] | None:
    """scene → split from the descriptor's "splits" (an object or a file) or root/splits.json, else None.
    The file is {"train": [scene names], "val": […], "test": […]}."""
    obj, where = d.get("splits"), d.get("_dir", root) / DESCRIPTOR
    if isinstance(obj, str):
        where = d["_dir"] / obj
        obj = read_json(where, "split list")
    elif obj is None and (root / "splits.json").is_file():
        where = root / "splits.json"
        obj = read_json(where, "split list")
    if obj is None:
        return None
    if not isinstance(obj, dict) or not set(obj) <= set(SPLITS) or not all(isinstance(v, list) for v in obj.values()):
        raise DatasetError(f"{where}: splits are {{\"train\": [scene names], \"val\": [...], \"test\": [...]}}")
    return {str(scene): split for split, scenes in obj.items() for scene in scenes}
