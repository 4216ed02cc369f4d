"""`SwarmFrame`: one time step of a whole swarm as numpy arrays, the interface every dataset reader
returns: the synthetic benchmark (`reader.py`), nuScenes-format swarms such as Air-Co-Pred and UAV3D
(`nuscenes.py`) and COLMAP reconstructions such as GauUScene (`colmap.py`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcop_edge.runtime.grid import EgoGrid


@dataclass(frozen=True)
class SwarmFrame:
    """K UAVs with N cameras each at one frame; arrays are indexed by UAV first."""

    scene: str
    frame: int
    timestamp_us: int
    grid: EgoGrid  # the ego grid every UAV's labels live in
    camera_names: tuple[str, ...]  # [N]
    images: np.ndarray  # uint8 [K, N, H, W, 3] RGB; [K, N, 0, 0, 3] when loaded without images
    image_size: np.ndarray  # int64 [K, N, 2] (width, height) of every camera, also without images
    intrinsics: np.ndarray  # float64 [K, N, 3, 3]
    cam_from_ego: np.ndarray  # float64 [K, N, 4, 4]
    ego_to_pixel: np.ndarray  # float64 [K, N, 4, 4] = pad(K) · cam_from_ego
    world_from_ego: np.ndarray  # float64 [K, 4, 4] ego frame pose in the shared world (ENU) frame
    position: np.ndarray  # float64 [K, 3] UAV (camera centre) in the world frame
    attitude: np.ndarray  # float64 [K, 3] yaw, pitch (nose down +), roll (right wing down +), radians
    altitude: np.ndarray  # float64 [K] height above the ego grid's z = 0
    semantics: np.ndarray  # uint8 [K, X, Y, Z] class ids 0..6 (6 = free)
    mask_camera: np.ndarray  # bool [K, X, Y, Z] observed by this UAV's cameras
    mask_swarm: np.ndarray  # bool [K, X, Y, Z] observed by any camera of the swarm
    mask_lidar: np.ndarray | None = None  # bool [K, X, Y, Z] where an Occ3D-style label file has one

    @property
    def num_uavs(self) -> int:
        return self.images.shape[0]

    @property
    def num_cameras(self) -> int:
        return self.images.shape[1]


@dataclass(frozen=True)
class SwarmPoses:
    """Where the swarm's cameras were at one frame, without images or labels: what `mcop-edge annotate`
    needs, and what every reader builds a `SwarmFrame` on."""

    scene: str
    frame: int
    timestamp_us: int
    uav_names: tuple[str, ...]  # [K] folder names of the UAVs' label files
    camera_names: tuple[str, ...]  # [N]
    image_size: np.ndarray  # int64 [K, N, 2] (width, height)
    intrinsics: np.ndarray  # float64 [K, N, 3, 3]
    cam_from_ego: np.ndarray  # float64 [K, N, 4, 4]
    world_from_ego: np.ndarray  # float64 [K, 4, 4]
    position: np.ndarray  # float64 [K, 3]
    attitude: np.ndarray  # float64 [K, 3] yaw, pitch, roll
    altitude: np.ndarray  # float64 [K]

    @property
    def num_uavs(self) -> int:
        return self.world_from_ego.shape[0]

    def world_from_cam(self, k: int, c: int) -> np.ndarray:
        """Pose [4, 4] of UAV k's camera c in the world."""
        from mcop_edge.runtime import geometry as G

        return self.world_from_ego[k] @ G.invert_rigid(self.cam_from_ego[k, c])

    def ego_to_pixel(self) -> np.ndarray:
        """float64 [K, N, 4, 4] = pad(K) · cam_from_ego."""
        P = np.zeros(self.cam_from_ego.shape)
        P[..., :3, :3] = self.intrinsics
        P[..., 3, 3] = 1.0
        return P @ self.cam_from_ego


def swarm_frame(poses: SwarmPoses, grid: EgoGrid, images: np.ndarray | None, labels: dict[str, np.ndarray]) -> SwarmFrame:
    """A `SwarmFrame` of `poses` with images uint8 [K, N, H, W, 3] (None: none loaded) and labels
    {semantics, mask_camera, mask_swarm[, mask_lidar]}, each stacked [K, X, Y, Z]."""
    K, N = poses.image_size.shape[:2]
    if images is None:
        images = np.zeros((K, N, 0, 0, 3), np.uint8)
    return SwarmFrame(scene=poses.scene, frame=poses.frame, timestamp_us=poses.timestamp_us, grid=grid,
                      camera_names=poses.camera_names, images=images, image_size=poses.image_size,
                      intrinsics=poses.intrinsics, cam_from_ego=poses.cam_from_ego, ego_to_pixel=poses.ego_to_pixel(),
                      world_from_ego=poses.world_from_ego, position=poses.position, attitude=poses.attitude,
                      altitude=poses.altitude, semantics=labels["semantics"], mask_camera=labels["mask_camera"],
                      mask_swarm=labels["mask_swarm"], mask_lidar=labels.get("mask_lidar"))


@dataclass(frozen=True)
class Box:
    """An annotated object at one frame (nuScenes' sample_annotation): a box in the world frame."""

    centre: np.ndarray  # float64 [3] world, the box's middle
    size: tuple[float, float, float]  # width, length, height (nuScenes' order), metres
    rotation: np.ndarray  # float64 [3, 3] world from box (x along the length, y the width, z up)
    label: int  # our class id


class FrameIndex:
    """`len(ds)` and `ds[i]` over a reader's `keys` [(scene, frame)], loading through its `load`."""

    keys: list[tuple[str, int]]

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, i: int) -> SwarmFrame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        return self.load(*self.keys[i])
