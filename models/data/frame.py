"""`SwarmFrame`: one time step of a whole swarm as numpy arrays, the interface every dataset reader
(the synthetic benchmark now, Air-Co-Pred-Occ / UAV3D-Occ / GauUScene-Occ later) returns."""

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
    images: np.ndarray  # uint8 [K, N, H, W, 3] RGB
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

    @property
    def num_uavs(self) -> int:
        return self.images.shape[0]

    @property
    def num_cameras(self) -> int:
        return self.images.shape[1]
