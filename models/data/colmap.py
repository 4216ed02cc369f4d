"""Reader of COLMAP reconstructions flown by several UAVs (GauUScene style), described by an
mcop-dataset.json with "source": "colmap" (docs/DATASET.md):

- `world_from_colmap`: the similarity that makes the model metric and z up, which COLMAP cannot
  know: {"scale": s, "rotation": [[3 × 3]] | "up": [x, y, z] (the up direction in model
  coordinates), "translation": [x, y, z]} or a 4 × 4 matrix; identity when absent;
- `ground_z`: the ground's height in that world, or "auto" (the default): the 2nd percentile of the
  sparse points' heights;
- `scenes`: one entry per swarm (or one object at the top level): the model folder, the image folder,
  `flights` {uav: image-name prefix} (default: the first folder of each image name), and the
  grouping into frames: `frames` (a file or list of [one image name per UAV]) or `timestamps` (a CSV
  of name,timestamp_us, or {"regex": with one group of digits, "unit": "s" | "ms" | "us"}) with
  `max_dt_s` (0.25); optional `frame_range` [start, stop] and `split`.

Each UAV has one camera (its name `front`); the camera is the body. Its ego grid sits on the ground
below the camera centre, turned to the heading it looks along (`geometry.camera_heading`)."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G

from .colmap_model import read_cameras, read_images, read_points3d
from .descriptor import read_json
from .frame import SwarmPoses
from .real import RealDataset, dataset_root
from .reader import SPLITS, DatasetError

CAMERA_NAMES = ("front",)
UNITS_US = {"s": 1_000_000, "ms": 1_000, "us": 1}


def similarity(obj, where: Path) -> tuple[float, np.ndarray]:
    """(scale, world_from_colmap [4, 4] with a unit rotation) of the descriptor's world_from_colmap:
    a world point is R · (s · x) + t."""
    if obj is None:
        return 1.0, np.eye(4)
    try:
        if isinstance(obj, list):
            M = np.array(obj, dtype=np.float64).reshape(4, 4)
            s = float(np.cbrt(np.linalg.det(M[:3, :3])))
            R, t = M[:3, :3] / s, M[:3, 3]
        else:
            s = float(obj.get("scale", 1.0))
            if "rotation" in obj:
                R = np.array(obj["rotation"], dtype=np.float64).reshape(3, 3)
            else:
                R = _rotation_to_z(np.array(obj.get("up", [0.0, 0.0, 1.0]), dtype=np.float64))
            t = np.array(obj.get("translation", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)
    except (TypeError, ValueError, AttributeError) as e:
        raise DatasetError(f"{where}: world_from_colmap must be a 4 × 4 similarity or {{\"scale\", \"rotation\" | "
                           f"\"up\", \"translation\"}}: {e}") from None
    if not (np.isfinite(s) and s > 0) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise DatasetError(f"{where}: world_from_colmap must have a positive scale and a proper rotation")
    return s, G.rigid(R, t)


def _rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the direction `up` to +z."""
    n = np.linalg.norm(up)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("up must be a non-zero vector")
    a, z = up / n, np.array([0.0, 0.0, 1.0])
    v, c = np.cross(a, z), float(a @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + V + V @ V / (1 + c)


class ColmapDataset(RealDataset):
    """Swarm frames grouped from the flights of COLMAP reconstructions; `ds[i]` is a `SwarmFrame`."""

    def __init__(self, path: str | Path, split: str | None = None) -> None:
        self.root, self.descriptor = dataset_root(path)
        d = self.descriptor
        self.where = d["_dir"] / "mcop-dataset.json" if "source" in d else self.root
        self.scale, self.world_from_colmap = similarity(d.get("world_from_colmap"), self.where)
        entries = d.get("scenes", [{k: v for k, v in d.items() if not k.startswith("_")}])
        if not isinstance(entries, list) or not entries:
            raise DatasetError(f"{self.where}: \"scenes\" must be a list of scene objects")
        self.camera_names = CAMERA_NAMES
        self._stamps: dict[str, int] = {}  # image name → timestamp µs, where the grouping had them
        self._scenes: dict[str, dict] = {}
        self._frames, self._split = {}, {}
        uav_names = None
        for i, e in enumerate(entries):
            scene = self._read_scene(e, i)
            if uav_names is None:
                uav_names = scene["uavs"]
            elif scene["uavs"] != uav_names:
                raise DatasetError(f"{self.where}: every scene must have the same UAVs ({uav_names} vs {scene['uavs']})")
            self._scenes[scene["name"]] = scene
            self._frames[scene["name"]] = len(scene["frames"])
            self._split[scene["name"]] = scene["split"]
        self.uav_names = tuple(uav_names)
        self.image_size = None
        self._finish(split, None)
        self.ground_z = self._ground_z(d.get("ground_z", "auto"))

    def _read_scene(self, e: dict, i: int) -> dict:
        model = self.root / e.get("model", "sparse/0" if (self.root / "sparse/0").is_dir() else
                                  "sparse" if (self.root / "sparse").is_dir() else ".")
        cameras, images = read_cameras(model), read_images(model)
        by_name = {img.name: img for img in images.values()}
        flights = self._flights(e, by_name)
        if "frames" in e:
            frames = self._listed_frames(e["frames"], flights, by_name)
        else:
            frames = self._timed_frames(e, flights, by_name)
        if "frame_range" in e:
            a, b = e["frame_range"]
            frames = frames[a:b]
        if not frames:
            raise DatasetError(f"{self.where}: scene {e.get('name', i)} groups no swarm frame from {model}")
        split = e.get("split", "train")
        if split not in SPLITS:
            raise DatasetError(f"{self.where}: scene split {split!r} is not one of {SPLITS}")
        for names in frames:
            for n in names:
                if by_name[n].camera_id not in cameras:
                    raise DatasetError(f"{model}: image {n} names camera {by_name[n].camera_id}, which the cameras "
                                       "file does not have")
        return {"name": str(e.get("name", self.root.resolve().name if len(self.descriptor.get("scenes", [1])) == 1
                                  else f"scene_{i}")),
                "model": model, "images_dir": self.root / e.get("images", "images"), "uavs": list(flights),
                "frames": frames, "split": split, "cameras": cameras, "by_name": by_name}

    def _flights(self, e: dict, by_name: dict) -> dict[str, list[str]]:
        """uav → its image names, sorted; from prefixes (the UAVs in the descriptor's order), or the first
        folder of each name (the UAVs sorted)."""
        spec = e.get("flights")
        out: dict[str, list[str]] = {}
        if spec is None:
            for name in by_name:
                if "/" not in name:
                    raise DatasetError(f"{self.where}: image {name} has no folder; name the flights by prefix with "
                                       "\"flights\": {uav: prefix}")
                out.setdefault(name.split("/")[0], []).append(name)
        else:
            if not isinstance(spec, dict) or not spec:
                raise DatasetError(f"{self.where}: \"flights\" must map UAV names to image-name prefixes")
            for uav, prefix in spec.items():
                out[uav] = [n for n in by_name if n.startswith(prefix)]
                if not out[uav]:
                    raise DatasetError(f"{self.where}: no image name starts with {prefix!r} (flight {uav})")
        return {uav: sorted(names) for uav, names in (out.items() if spec is not None else sorted(out.items()))}

    def _listed_frames(self, spec, flights: dict, by_name: dict) -> list[tuple[str, ...]]:
        rows = read_json(self.root / spec, "frame list") if isinstance(spec, str) else spec
        if not isinstance(rows, list):
            raise DatasetError(f"{self.where}: \"frames\" must be a list of [one image name per UAV]")
        out = []
        for n, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != len(flights):
                raise DatasetError(f"{self.where}: frame {n} must list {len(flights)} image names, one per UAV "
                                   f"({', '.join(flights)})")
            for name in row:
                if name not in by_name:
                    raise DatasetError(f"{self.where}: frame {n} names image {name!r}, which the model does not have")
            out.append(tuple(row))
        return out

    def _timestamps(self, spec, names: list[str]) -> dict[str, int]:
        if isinstance(spec, str):
            path = self.root / spec
            try:
                with path.open(newline="") as fh:
                    table = {row[0]: int(row[1]) for row in csv.reader(fh) if row and not row[0].startswith("#")}
            except (OSError, ValueError, IndexError) as e:
                raise DatasetError(f"{path}: expected rows of image name,timestamp_us: {e}") from None
        elif isinstance(spec, dict) and "regex" in spec:
            unit = UNITS_US.get(spec.get("unit", "us"))
            if unit is None:
                raise DatasetError(f"{self.where}: timestamps unit must be one of {list(UNITS_US)}")
            rx = re.compile(spec["regex"])
            table = {}
            for n in names:
                m = rx.search(n)
                if m:
                    table[n] = int(m.group(1)) * unit
        else:
            raise DatasetError(f"{self.where}: \"timestamps\" must be a CSV file or {{\"regex\", \"unit\"}}")
        missing = [n for n in names if n not in table]
        if missing:
            raise DatasetError(f"{self.where}: no timestamp for images {missing[:3]}")
        return table

    def _timed_frames(self, e: dict, flights: dict, by_name: dict) -> list[tuple[str, ...]]:
        """For each image of the first flight, the nearest image in time of every other flight, when all
        lie within max_dt_s; each image used at most once."""
        if "timestamps" not in e:
            raise DatasetError(f"{self.where}: group the flights into frames with \"frames\" or \"timestamps\"")
        stamps = self._timestamps(e["timestamps"], [n for names in flights.values() for n in names])
        max_dt = float(e.get("max_dt_s", 0.25)) * 1e6
        uavs = list(flights)
        series = {u: sorted(flights[u], key=lambda n: stamps[n]) for u in uavs}
        times = {u: np.array([stamps[n] for n in series[u]], np.int64) for u in uavs}
        out, used = [], {u: set() for u in uavs}
        for name in series[uavs[0]]:
            t0, row = stamps[name], [name]
            for u in uavs[1:]:
                i = int(np.argmin(np.abs(times[u] - t0)))
                if abs(times[u][i] - t0) > max_dt or i in used[u]:
                    break
                row.append(series[u][i])
            else:
                for u, n in zip(uavs[1:], row[1:]):
                    used[u].add(series[u].index(n))
                out.append(tuple(row))
        self._stamps.update(stamps)
        return out

    def _ground_z(self, ground) -> float:
        if ground != "auto":
            try:
                return float(ground)
            except (TypeError, ValueError):
                raise DatasetError(f"{self.where}: ground_z must be a number or \"auto\"") from None
        heights = []
        for scene in self._scenes.values():
            xyz, _ = read_points3d(scene["model"])
            if len(xyz):
                heights.append(G.transform_points(self.world_from_colmap, self.scale * xyz)[:, 2])
        if not heights:
            raise DatasetError(f"{self.where}: ground_z is \"auto\" but the model has no points3D; give ground_z")
        return float(np.percentile(np.concatenate(heights), 2))

    def world_from_camera(self, scene: str, name: str) -> np.ndarray:
        """Metric pose [4, 4] of image `name`'s camera in the aligned world."""
        img = self._scenes[scene]["by_name"][name]
        R = G.rotation_from_quaternion(img.qvec)
        centre = -R.T @ np.asarray(img.tvec)
        return self.world_from_colmap @ G.rigid(R.T, self.scale * centre)

    def label_dir(self, scene: str, frame: int) -> str:
        self._check_frame(scene, frame)
        return f"{scene}/frame_{frame:04d}"

    def image_paths(self, scene: str, frame: int) -> list[list[Path]]:
        self._check_frame(scene, frame)
        s = self._scenes[scene]
        return [[s["images_dir"] / name] for name in s["frames"][frame]]

    def poses(self, scene: str, frame: int) -> SwarmPoses:
        self._check_frame(scene, frame)
        s = self._scenes[scene]
        names = s["frames"][frame]
        K_ = len(names)
        size, intr = np.zeros((K_, 1, 2), np.int64), np.zeros((K_, 1, 3, 3))
        cam_from_ego, w_e = np.zeros((K_, 1, 4, 4)), np.zeros((K_, 4, 4))
        position, attitude, altitude = np.zeros((K_, 3)), np.zeros((K_, 3)), np.zeros(K_)
        for k, name in enumerate(names):
            cam = s["cameras"][s["by_name"][name].camera_id]
            intr[k, 0], size[k, 0] = cam.K(s["model"]), (cam.width, cam.height)
            w_c = self.world_from_camera(scene, name)
            yaw = G.camera_heading(w_c)
            position[k], attitude[k] = w_c[:3, 3], (yaw, 0.0, 0.0)
            w_e[k] = G.world_from_ego(position[k], yaw)
            w_e[k, 2, 3] = self.ground_z
            altitude[k] = position[k, 2] - self.ground_z
            cam_from_ego[k, 0] = G.invert_rigid(w_c) @ w_e[k]
        return SwarmPoses(scene=scene, frame=frame, timestamp_us=int(self._stamps.get(names[0], frame)),
                          uav_names=self.uav_names, camera_names=self.camera_names, image_size=size, intrinsics=intr,
                          cam_from_ego=cam_from_ego, world_from_ego=w_e, position=position, attitude=attitude,
                          altitude=altitude)
