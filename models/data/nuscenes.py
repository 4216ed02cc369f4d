"""Reader of nuScenes-format UAV swarms (Air-Co-Pred, UAV3D, or any layout named in an
mcop-dataset.json): the JSON tables scene, sample, sample_data, calibrated_sensor, ego_pose and
sensor, read with the standard library (no devkit), and Occ3D-style labels beside them.

One sample is one swarm frame. Each camera's world pose is its sample_data's ego_pose times its
calibrated_sensor (rotations are (w, x, y, z) quaternions; camera frames are OpenCV optical, pixel
centres at integers). A UAV's body pose is the ego_pose of its first camera; its ego grid sits on
the ground (`ground_z`, default 0) below it, turned by its yaw (docs/DATASET.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G

from .descriptor import LAYOUTS, Layout, explicit_splits, layout_for_channels, parse_layout, read_json
from mcop_edge.runtime.classes import CLASS_NAMES

from .frame import Box, SwarmPoses
from .real import RealDataset, dataset_root, ego_pose
from .reader import DatasetError

TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")
BOX_TABLES = ("sample_annotation", "instance", "category")  # optional: boxes for `mcop-edge annotate`
# category-name prefix → our class, for boxes (the first match wins; other categories are skipped)
BOX_CLASSES = {"vehicle.": "vehicle", "human.": "others", "movable_object.": "others", "static_object.": "others"}
DEFAULT_VOXEL = 0.4  # the paper's voxel for its CARLA sets, used when the labels have no grid.json


class Tables:
    """The tables of one version folder, each indexed by token."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.rows: dict[str, list[dict]] = {}
        for name in TABLES + BOX_TABLES:
            path = folder / f"{name}.json"
            if name in BOX_TABLES and not path.is_file():
                self.rows[name] = []
                continue
            rows = read_json(path, "nuScenes table")
            if not isinstance(rows, list) or not all(isinstance(r, dict) and "token" in r for r in rows):
                raise DatasetError(f"{path} must be a list of records with a \"token\"")
            self.rows[name] = rows
        self.by_token = {name: {r["token"]: r for r in rows} for name, rows in self.rows.items()}
        self.annotations: dict[str, list[dict]] = {}
        for r in self.rows["sample_annotation"]:
            self.annotations.setdefault(r.get("sample_token"), []).append(r)

    def get(self, table: str, token: str, referrer: str) -> dict:
        """The record `token` of `table`; DatasetError naming the files when the token dangles."""
        try:
            return self.by_token[table][token]
        except (KeyError, TypeError):
            raise DatasetError(f"{referrer} refers to {table} token {token!r}, which "
                               f"{self.folder / f'{table}.json'} does not have") from None


def _versions(root: Path, d: dict) -> list[Path]:
    if "versions" in d:
        folders = [root / v for v in d["versions"]]
    else:
        folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        if len(folders) > 1:
            folders = [p for p in folders if p.name != "v1.0-mini"]
    if not folders:
        raise DatasetError(f"{root} has no v1.0-* table folder")
    for f in folders:
        if not f.is_dir():
            raise DatasetError(f"missing table folder {f}")
    return folders


class NuScenesDataset(RealDataset):
    """Frames of a nuScenes-format swarm, optionally of one split; `ds[i]` is a `SwarmFrame`."""

    def __init__(self, path: str | Path, split: str | None = None) -> None:
        self.root, self.descriptor = dataset_root(path)
        d = self.descriptor
        try:
            self.ground_z = float(d.get("ground_z", 0.0))
        except (TypeError, ValueError):
            raise DatasetError(f"{d['_dir']}: ground_z must be a number (metres, world frame)") from None
        self.versions = [Tables(f) for f in _versions(self.root, d)]
        channels = {r["channel"] for t in self.versions for r in t.rows["sensor"] if "channel" in r}
        sensor_files = self.versions[0].folder / "sensor.json"
        self.layout: Layout = parse_layout(d["layout"], d["_dir"]) if "layout" in d else \
            layout_for_channels(channels, sensor_files)
        unknown = self.layout.channels - channels
        if unknown:
            raise DatasetError(f"layout {self.layout.name} names camera channels {sorted(unknown)} that "
                               f"{sensor_files} does not have (it has {sorted(channels)[:12]})")
        self.camera_names = self.layout.camera_names
        self.uav_names = tuple(name for name, _ in self.layout.uavs)
        self.image_size = self.layout.image_size
        self._samples: dict[str, tuple[Tables, list[str]]] = {}
        order: list[tuple[str, str]] = []  # (version folder name, scene name) in table order
        for tables in self.versions:
            for scene in tables.rows["scene"]:
                name = scene.get("name", scene["token"])
                if name in self._samples:
                    raise DatasetError(f"scene {name!r} appears twice ({tables.folder / 'scene.json'})")
                self._samples[name] = (tables, self._chain(tables, scene))
                order.append((tables.folder.name, name))
        self._frames = {name: len(chain) for name, (_, chain) in self._samples.items()}
        self._split = explicit_splits(d, self.root) or self._rule_splits(order)
        missing = [s for s in self._frames if s not in self._split]
        if missing:
            raise DatasetError(f"the split list puts no split on scenes {missing[:5]}")
        self._index_sample_data()
        self._finish(split, DEFAULT_VOXEL if self.layout.name in LAYOUTS else None)

    def _chain(self, t: Tables, scene: dict) -> list[str]:
        """The scene's sample tokens from first_sample_token along `next`, checked against its table."""
        where = t.folder / "scene.json"
        token, chain, seen = scene.get("first_sample_token"), [], set()
        while token:
            if token in seen:
                raise DatasetError(f"{t.folder / 'sample.json'}: the samples of scene {scene.get('name')} loop")
            sample = t.get("sample", token, f"{where} (scene {scene.get('name')})")
            if sample.get("scene_token") != scene["token"]:
                raise DatasetError(f"{t.folder / 'sample.json'}: sample {token} is in the chain of scene "
                                   f"{scene.get('name')} but names scene_token {sample.get('scene_token')!r}")
            seen.add(token)
            chain.append(token)
            token = sample.get("next")
        if not chain:
            raise DatasetError(f"{where}: scene {scene.get('name')} has no samples")
        n = scene.get("nbr_samples")
        if n is not None and n != len(chain):
            raise DatasetError(f"{where}: scene {scene.get('name')} says nbr_samples {n}, its chain has {len(chain)}")
        return chain

    def _rule_splits(self, order: list[tuple[str, str]]) -> dict[str, str]:
        lay = self.layout
        if lay.train_scenes is None:
            raise DatasetError(f"layout {lay.name} has no split rule: give \"splits\" in the descriptor or a "
                               f"{self.root / 'splits.json'}")
        out, n = {}, 0
        for version, name in order:
            if version in lay.test_versions:
                out[name] = "test"
                continue
            if n < lay.train_scenes:
                out[name] = "train"
            elif lay.val_scenes is None or n < lay.train_scenes + lay.val_scenes:
                out[name] = "val"
            else:
                out[name] = "test"
            n += 1
        return out

    def _index_sample_data(self) -> None:
        """(sample token, channel) → key-frame sample_data record, for every version."""
        self._sd: dict[tuple[str, str], tuple[Tables, dict]] = {}
        for t in self.versions:
            for sd in t.rows["sample_data"]:
                if sd.get("is_key_frame", True) is False:
                    continue
                cs = t.get("calibrated_sensor", sd.get("calibrated_sensor_token"),
                           f"{t.folder / 'sample_data.json'} (record {sd['token']})")
                sensor = t.get("sensor", cs.get("sensor_token"),
                               f"{t.folder / 'calibrated_sensor.json'} (record {cs['token']})")
                self._sd[(sd.get("sample_token"), sensor.get("channel"))] = (t, sd)

    def _record(self, sample: str, channel: str, scene: str) -> tuple[Tables, dict]:
        try:
            return self._sd[(sample, channel)]
        except KeyError:
            raise DatasetError(f"sample {sample} of scene {scene} has no key-frame {channel} image in "
                               f"sample_data.json") from None

    def boxes(self, scene: str, frame: int) -> list[Box]:
        """The sample's annotated boxes whose category maps to one of our classes (`box_classes` in the
        descriptor, default BOX_CLASSES); what `mcop-edge annotate` paints into each frame."""
        self._check_frame(scene, frame)
        tables, chain = self._samples[scene]
        classes = self.descriptor.get("box_classes", BOX_CLASSES)
        out = []
        for a in tables.annotations.get(chain[frame], []):
            where = f"{tables.folder / 'sample_annotation.json'} (record {a.get('token')})"
            inst = tables.get("instance", a.get("instance_token"), where)
            name = tables.get("category", inst.get("category_token"), f"{tables.folder / 'instance.json'}").get("name", "")
            cls = next((c for prefix, c in classes.items() if name.startswith(prefix)), None)
            if cls is None:
                continue
            if cls not in CLASS_NAMES[:-1]:
                raise DatasetError(f"{self.descriptor['_dir']}: box_classes maps {name!r} to {cls!r}; choose one of "
                                   f"{CLASS_NAMES[:-1]}")
            try:
                out.append(Box(np.array(a["translation"], dtype=np.float64), tuple(float(v) for v in a["size"]),
                               G.rotation_from_quaternion(a["rotation"]), CLASS_NAMES.index(cls)))
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{where}: not a box (translation, size, rotation): {e}") from None
        return out

    def label_dir(self, scene: str, frame: int) -> str:
        self._check_frame(scene, frame)
        return f"{scene}/{self._samples[scene][1][frame]}"

    def image_paths(self, scene: str, frame: int) -> list[list[Path]]:
        self._check_frame(scene, frame)
        sample = self._samples[scene][1][frame]
        return [[self.root / self._record(sample, ch, scene)[1]["filename"] for _, ch in cams]
                for _, cams in self.layout.uavs]

    def poses(self, scene: str, frame: int) -> SwarmPoses:
        self._check_frame(scene, frame)
        tables, chain = self._samples[scene]
        sample = tables.get("sample", chain[frame], "scene chain")
        K_, N = len(self.layout.uavs), len(self.camera_names)
        size, intr = np.zeros((K_, N, 2), np.int64), np.zeros((K_, N, 3, 3))
        cam_from_ego, w_e = np.zeros((K_, N, 4, 4)), np.zeros((K_, 4, 4))
        position, attitude, altitude = np.zeros((K_, 3)), np.zeros((K_, 3)), np.zeros(K_)
        for k, (_, cams) in enumerate(self.layout.uavs):
            for c, (_, channel) in enumerate(cams):
                t, sd = self._record(sample["token"], channel, scene)
                where = f"{t.folder / 'sample_data.json'} (record {sd['token']})"
                cs = t.get("calibrated_sensor", sd["calibrated_sensor_token"], where)
                ep = t.get("ego_pose", sd.get("ego_pose_token"), where)
                try:
                    world_from_body = G.rigid(G.rotation_from_quaternion(ep["rotation"]), ep["translation"])
                    body_from_cam = G.rigid(G.rotation_from_quaternion(cs["rotation"]), cs["translation"])
                    intr[k, c] = np.array(cs["camera_intrinsic"], dtype=np.float64).reshape(3, 3)
                except (KeyError, ValueError, TypeError) as e:
                    raise DatasetError(f"{t.folder}: the ego_pose or calibrated_sensor of {channel} in sample "
                                       f"{sample['token']} is not a pose with intrinsics: {e}") from None
                if c == 0:
                    w_e[k], position[k], attitude[k], altitude[k] = ego_pose(world_from_body, self.ground_z)
                cam_from_ego[k, c] = G.invert_rigid(world_from_body @ body_from_cam) @ w_e[k]
                size[k, c] = (int(sd.get("width", 0)), int(sd.get("height", 0)))
                if self.image_size is not None and tuple(size[k, c]) != self.image_size:
                    raise DatasetError(f"{where}: {channel} is {size[k, c][0]}×{size[k, c][1]}, layout "
                                       f"{self.layout.name} has {self.image_size[0]}×{self.image_size[1]} cameras")
        return SwarmPoses(scene=scene, frame=frame, timestamp_us=int(sample.get("timestamp", 0)),
                          uav_names=self.uav_names, camera_names=self.camera_names, image_size=size, intrinsics=intr,
                          cam_from_ego=cam_from_ego, world_from_ego=w_e, position=position, attitude=attitude,
                          altitude=altitude)
