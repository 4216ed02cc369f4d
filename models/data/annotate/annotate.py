"""`mcop-edge annotate`: the paper's occupancy annotation for data without labels (docs/DATASET.md).

1. Stream a labelled cloud or mesh (`cloud.py`) into world voxels of edge `world_res`, class votes
   per voxel (`voxelize.WorldVoxels`).
2. Per scene, cut the box that holds every UAV's ego grid and camera into a dense volume and fill
   the interiors a surface cloud leaves hollow (`voxelize.fill_enclosed`), its flood kept
   `close_holes` voxels off the surfaces so that a sparse cloud's holes do not let it in.
3. Per frame, paint the dataset's annotated boxes (vehicles in traffic, which a static cloud of the
   town cannot hold: nuScenes' sample_annotation) into the volume, then per UAV: `semantics` from sample points in each ego voxel (the generator's rule: free when
   no sample is solid, else the most frequent class), per-pixel depth by ray casting from each
   camera, `mask_camera` from its own cameras and `mask_swarm` from every camera of the swarm (the
   generator's visibility test, `synth/labels.py`).
4. Write `<out>/<label_dir>/<uav>/labels.npz` and `<out>/grid.json`; a scene is marked done in
   `<out>/.annotate/<scene>.json`, so a second run resumes after the last finished scene.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import CLASS_NAMES, FREE
from mcop_edge.runtime.grid import EgoGrid
from mcop_edge.runtime.images import scale_intrinsics

from ..descriptor import LabelMap, read_json
from ..occ3d import GRID_FILE
from ..synth.labels import DepthView, observed
from ..synth.raycast import cast, ego_semantics
from . import cloud as C
from .voxelize import MAT_CLASS, WorldVoxels, fill_enclosed, paint_boxes, unpaint

# Label grids per dataset (the paper's voxel sizes and ranges; the heights are ours, the paper gives none)
GRID_PRESETS = {
    "air-co-pred": EgoGrid((250, 250, 64), (0.4, 0.4, 0.4)),  # 100 m × 100 m × 25.6 m
    "uav3d": EgoGrid((280, 280, 64), (0.4, 0.4, 0.4)),  # 112 m × 112 m × 25.6 m
    "gauuscene": EgoGrid((250, 250, 40), (2.0, 2.0, 2.0)),  # 500 m × 500 m × 80 m
    "tiny": EgoGrid((64, 64, 16), (1.5625, 1.5625, 1.6)),  # the tiny model's grid, 100 m × 100 m × 25.6 m
}
MARKERS = ".annotate"


class AnnotateError(ValueError):
    """Bad settings or input for annotate; the message says which."""


@dataclass(frozen=True)
class AnnotateConfig:
    data: str  # the dataset whose cameras and poses are labelled (any source open_dataset reads)
    cloud: str  # labelled PLY (points or triangle mesh) or NPZ, in the dataset's world frame
    out: str | None = None  # label folder (default: the dataset's, DATA/gts)
    grid: EgoGrid = GRID_PRESETS["air-co-pred"]
    world_res: float | None = None  # world voxel edge (default: the smallest label voxel edge / 2)
    label_map: str | None = None  # JSON {source id: class name} for the cloud's labels (default: ours)
    label_field: str | None = None  # PLY property with the label (default: label, class, semantic, …)
    scenes: tuple[str, ...] = ()  # only these scenes (default: all)
    fill: bool = True  # fill enclosed interiors
    close_holes: int = 1  # the fill's flood keeps this many voxels off solids (holes up to 2n wide stay shut)
    boxes: bool = True  # paint the dataset's annotated boxes (nuScenes sample_annotation) into each frame
    max_image_width: int = 1600  # depth is cast at most this wide (K scaled); 5472-px images need not be
    chunk: int = 1_000_000  # points per chunk read from the cloud
    overwrite: bool = False  # redo scenes already marked done with other settings
    max_box_voxels: int = 1_000_000_000  # a scene's dense volume (1 byte per voxel, 3 more while filling)

    @property
    def res(self) -> float:
        return self.world_res if self.world_res is not None else min(self.grid.voxel_size) / 2.0

    def fingerprint(self) -> str:
        d = asdict(self)
        d = {k: d[k] for k in ("cloud", "grid", "world_res", "label_map", "label_field", "fill", "close_holes",
                          "boxes", "max_image_width")}
        d["world_res"] = self.res
        try:
            st = os.stat(self.cloud)
            d["cloud_file"] = [st.st_size, int(st.st_mtime)]
        except OSError:
            pass
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class SceneBox:
    lower: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    upper: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))

    def add(self, points: np.ndarray) -> None:
        self.lower = np.minimum(self.lower, points.min(0))
        self.upper = np.maximum(self.upper, points.max(0))


def grid_corners(grid: EgoGrid) -> np.ndarray:
    lo = grid.lower
    hi = lo + np.asarray(grid.extent)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def scene_box(ds, scene: str, frames: int, grid: EgoGrid, res: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """(lower corner on the lattice, shape) of the world box holding every ego grid and camera of the scene,
    one voxel of margin."""
    box = SceneBox()
    corners = grid_corners(grid)
    for f in range(frames):
        p = ds.poses(scene, f)
        for k in range(p.num_uavs):
            box.add(G.transform_points(p.world_from_ego[k], corners))
            for c in range(p.cam_from_ego.shape[1]):
                box.add(p.world_from_cam(k, c)[None, :3, 3])
    lower = (np.floor(box.lower / res) - 1) * res
    shape = tuple(int(n) for n in np.ceil((box.upper - lower) / res) + 1)
    return lower, shape


def depth_view(world_from_cam: np.ndarray, K: np.ndarray, size: tuple[int, int], mat: np.ndarray,
               lower: np.ndarray, res: float, max_width: int) -> DepthView:
    """Distance to the first solid voxel through every pixel centre, cast at most `max_width` wide."""
    W, H = size
    if W > max_width:
        w, h = max_width, max(1, int(round(H * max_width / W)))
        K, (W, H) = scale_intrinsics(K, (W, H), (w, h)), (w, h)
    R, origin = world_from_cam[:3, :3], world_from_cam[:3, 3]
    dirs = (G.pixel_rays(K, W, H, 1) @ R.T).reshape(-1, 3)
    t, *_ = cast(mat, lower, res, np.broadcast_to(origin, dirs.shape), dirs)
    return DepthView(world_from_cam, K, t.reshape(H, W))


def ego_labels(mat: np.ndarray, lower: np.ndarray, res: float, grid: EgoGrid, world_from_ego: np.ndarray) -> np.ndarray:
    """semantics uint8 [X, Y, Z] of an ego grid placed at `world_from_ego` in the dense volume."""
    sub = int(max(2, np.ceil(max(grid.voxel_size) / res - 1e-9)))
    out = np.empty(grid.shape, np.uint8)
    ego_semantics(mat, MAT_CLASS, np.ascontiguousarray(lower, np.float64), float(res),
                  np.ascontiguousarray(world_from_ego), np.asarray(grid.shape, np.int64),
                  np.asarray(grid.voxel_size, np.float64), grid.lower, sub, FREE, out)
    return out


def _save(path: Path, **arrays: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    with tmp.open("wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def voxelize_cloud(cfg: AnnotateConfig, progress: bool) -> tuple[WorldVoxels, float]:
    label_map = LabelMap.identity() if cfg.label_map is None else \
        LabelMap.parse(read_json(Path(cfg.label_map), "label map"), Path(cfg.label_map))
    vox = WorldVoxels(cfg.res)
    from tqdm import tqdm

    start = time.perf_counter()
    bar = tqdm(desc="voxelize", unit=" pts", unit_scale=True, disable=not progress)
    for xyz, labels in C.chunks(cfg.cloud, cfg.chunk, spacing=cfg.res / 2, label_field=cfg.label_field):
        if labels.size and (labels.min() < 0 or labels.max() > 254):
            raise C.CloudError(f"{cfg.cloud}: labels must be class ids 0..254, got {labels.min()}..{labels.max()}")
        mapped = label_map.apply(labels, Path(cfg.cloud)).astype(np.int64)
        try:
            vox.add(xyz, mapped)
        except ValueError as e:  # a point too far from the origin for this voxel size
            raise C.CloudError(f"{cfg.cloud}: {e}") from None
        bar.update(len(labels))
    bar.close()
    return vox, time.perf_counter() - start


def annotate(cfg: AnnotateConfig, progress: bool = True) -> dict:
    """Label every UAV-frame of the dataset (see the module's docstring); returns a summary."""
    from ..source import open_dataset

    ds = open_dataset(cfg.data)
    out = Path(cfg.out) if cfg.out else getattr(ds, "labels_root", None)
    if out is None:
        raise AnnotateError(f"{cfg.data} has no label folder of its own; give --out")
    scenes = ds.scene_frames()
    unknown = [s for s in cfg.scenes if s not in scenes]
    if unknown:
        raise AnnotateError(f"no scene {unknown[0]!r} in {cfg.data}; it has {', '.join(list(scenes)[:5])}")
    todo = {s: n for s, n in scenes.items() if not cfg.scenes or s in cfg.scenes}
    fp = cfg.fingerprint()
    grid_path = out / GRID_FILE
    if grid_path.is_file():
        old = read_json(grid_path, "label grid")
        if [old.get("shape"), old.get("voxel_size")] != [list(cfg.grid.shape), list(cfg.grid.voxel_size)] \
                and not cfg.overwrite:
            raise AnnotateError(f"{out} holds labels on another grid ({old.get('shape')} of {old.get('voxel_size')} "
                                "m); choose another --out or pass --overwrite")
    skipped = []
    for s in todo:
        marker = out / MARKERS / f"{s}.json"
        if marker.is_file():
            m = read_json(marker, "annotate marker")
            if m.get("fingerprint") == fp:
                skipped.append(s)
                continue
            if not cfg.overwrite:
                raise AnnotateError(f"scene {s} was annotated with other settings ({marker}); pass --overwrite "
                                    "to redo it, or choose another --out")
    todo = {s: n for s, n in todo.items() if s not in skipped}
    summary = {"out": str(out), "scenes_done": [], "scenes_skipped": skipped, "uav_frames": 0, "fingerprint": fp,
               "world_res": cfg.res, "grid": {"shape": list(cfg.grid.shape), "voxel_size": list(cfg.grid.voxel_size)}}
    if not todo:
        return summary
    vox, t_vox = voxelize_cloud(cfg, progress)
    summary.update(points=vox.points, world_voxels=len(vox), voxelize_seconds=round(t_vox, 1))
    if len(vox) == 0:
        raise AnnotateError(f"{cfg.cloud} has no occupied point (all free, or empty)")
    _write_json(grid_path, {"shape": list(cfg.grid.shape), "voxel_size": list(cfg.grid.voxel_size),
                            "classes": list(CLASS_NAMES), "written_by": "mcop-edge annotate"})
    from tqdm import tqdm

    bar = tqdm(total=sum(n * len(ds.poses(s, 0).uav_names) for s, n in todo.items()), desc="annotate",
               unit="uav-frame", disable=not progress)
    start = time.perf_counter()
    filled = 0
    for scene, frames in todo.items():
        lower, shape = scene_box(ds, scene, frames, cfg.grid, cfg.res)
        if np.prod(shape, dtype=np.int64) > cfg.max_box_voxels:
            raise AnnotateError(f"scene {scene} spans {' × '.join(f'{n * cfg.res:.0f}' for n in shape)} m: "
                                f"{np.prod(shape, dtype=np.int64):,} world voxels of {cfg.res} m, more than "
                                f"{cfg.max_box_voxels:,}; use a coarser --world-res, or split the scene")
        mat = vox.dense(lower, shape)
        if cfg.fill:
            filled += fill_enclosed(mat, cfg.close_holes)
        for f in range(frames):
            p = ds.poses(scene, f)
            boxes = ds.boxes(scene, f) if cfg.boxes and hasattr(ds, "boxes") else []
            painted = paint_boxes(mat, lower, cfg.res, boxes)
            summary["boxes"] = summary.get("boxes", 0) + len(boxes)
            views = [[depth_view(p.world_from_cam(k, c), p.intrinsics[k, c], tuple(p.image_size[k, c]), mat, lower,
                                 cfg.res, cfg.max_image_width) for c in range(p.cam_from_ego.shape[1])]
                     for k in range(p.num_uavs)]
            for k, uav in enumerate(p.uav_names):
                w_e = p.world_from_ego[k]
                mask_camera = observed(cfg.grid, w_e, views[k])
                peers = [v for j, per in enumerate(views) if j != k for v in per]
                _save(out / ds.label_dir(scene, f) / uav / "labels.npz",
                      semantics=ego_labels(mat, lower, cfg.res, cfg.grid, w_e), mask_camera=mask_camera,
                      mask_swarm=observed(cfg.grid, w_e, peers, already=mask_camera))
                bar.update(1)
                summary["uav_frames"] += 1
            unpaint(mat, painted)
        _write_json(out / MARKERS / f"{scene}.json", {"fingerprint": fp, "frames": frames,
                                                      "box_lower": lower.tolist(), "box_shape": list(shape)})
        summary["scenes_done"].append(scene)
    bar.close()
    summary.update(filled_voxels=filled, label_seconds=round(time.perf_counter() - start, 1))
    return summary
