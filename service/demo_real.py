"""The demo's frames from a real dataset (nuScenes format, COLMAP; docs/DATASET.md): the dataset's
own image files as uploads, each UAV's body pose as the request's pose, each camera as a
[[cameras]] table of its daemon, and the labels fitted to the model's grid for the figures.
The training side's readers (numpy only) are imported here, inside the demo's handler."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.manifest import read_manifest

MOUNT_TOLERANCE_DEG = 0.5  # how far a camera may be from a yaw-and-pitch mount at the body origin …
MOUNT_OFFSET_M = 0.05  # … and how far from the body origin


class RealFrames:
    """Frames of a real dataset, as the demo plays them (`demo.UavFrame`)."""

    def __init__(self, data: str | Path, models: str, error) -> None:
        from mcop_edge.models.data.reader import DatasetError
        from mcop_edge.models.data.source import ModelInput, open_dataset

        self.error, self.dataset_error = error, DatasetError
        m = read_manifest(models)
        try:
            self.ds = open_dataset(data)
        except DatasetError as e:
            raise error(str(e)) from None
        self.fit = ModelInput(tuple(m.image_size), m.grid)
        if len(self.ds.camera_names) != len(m.camera_names):
            raise error(f"{data} has {len(self.ds.camera_names)} cameras per UAV, the model takes "
                        f"{len(m.camera_names)}")
        self.ground_z = getattr(self.ds, "ground_z", 0.0)
        self._cache: dict[tuple[str, int], tuple] = {}

    def scenes(self) -> dict[str, tuple[int, int]]:
        """{scene: (frames, UAVs)}."""
        uavs = len(self.ds.uav_names)
        return {s: (n, uavs) for s, n in self.ds.scene_frames().items()}

    def default_scene(self) -> str:
        frames = self.ds.scene_frames()
        return next((s for s in frames if self.ds.split_of(s) == "val"), next(iter(frames)))

    def _frame(self, scene: str, frame: int):
        key = (scene, frame)
        if key not in self._cache:
            try:
                poses = self.ds.poses(scene, frame)
                labels = self.fit.fit(self.ds.load(scene, frame, images=False))
                paths = self.ds.image_paths(scene, frame)
            except self.dataset_error as e:
                raise self.error(str(e)) from None
            self._cache = {key: (poses, labels, paths)}
        return self._cache[key]

    def uav_frame(self, scene: str, frame: int, k: int):
        from .demo import UavFrame

        poses, labels, paths = self._frame(scene, frame)
        yaw, pitch, roll = (float(v) for v in poses.attitude[k])
        position = poses.position[k] - np.array([0.0, 0.0, self.ground_z])  # the daemons' ground is z = 0
        world_from_body = G.rigid(G.body_attitude(yaw, pitch, roll), position)
        cams = []
        for c, name in enumerate(poses.camera_names):
            world_from_cam = poses.world_from_cam(k, c).copy()
            world_from_cam[2, 3] -= self.ground_z
            mount_yaw, pitch_down = self._mount(G.invert_rigid(world_from_body) @ world_from_cam, scene, k, name)
            W, H = (int(v) for v in poses.image_size[k, c])
            cams.append({"name": name, "width": W, "height": H, "K": poses.intrinsics[k, c].tolist(),
                         "yaw_deg": math.degrees(mount_yaw), "pitch_down_deg": math.degrees(pitch_down)})
        pose = {"position": position.tolist(), "attitude": {"roll": roll, "pitch": -pitch, "yaw": math.pi / 2 - yaw}}
        truth = {"semantics": labels.semantics[k], "mask_camera": labels.mask_camera[k],
                 "mask_swarm": labels.mask_swarm[k]}
        return UavFrame(k, list(paths[k]), json.dumps(pose), tuple(position.tolist()), yaw, pitch, roll, cams, truth)

    def _mount(self, body_from_cam: np.ndarray, scene: str, k: int, name: str) -> tuple[float, float]:
        """(yaw, pitch down) of a camera mount; DemoError when the daemon's camera table cannot hold it."""
        axis = body_from_cam[:3, 2]
        yaw, pitch_down = math.atan2(axis[1], axis[0]), math.asin(float(np.clip(-axis[2], -1.0, 1.0)))
        R = G.camera_mount(yaw, pitch_down)
        angle = math.degrees(math.acos(float(np.clip((np.trace(R.T @ body_from_cam[:3, :3]) - 1) / 2, -1.0, 1.0))))
        offset = float(np.linalg.norm(body_from_cam[:3, 3]))
        if angle > MOUNT_TOLERANCE_DEG or offset > MOUNT_OFFSET_M:
            raise self.error(f"{scene}, UAV {k + 1}, camera {name}: the daemon's [[cameras]] table takes a mount of a "
                             f"yaw and a downward pitch at the body origin; this camera is {angle:.1f}° and "
                             f"{offset:.2f} m from that (docs/SERVE.md)")
        return yaw, pitch_down
