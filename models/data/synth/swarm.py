"""The swarm: camera rigs, UAV placement around a focus point, and per-frame poses.

Every pose is exact and recorded; calibration per camera follows docs/ARCHITECTURE.md §2 (`cam_from_ego`,
`K`, `ego_to_pixel`), built with the pure functions of `runtime.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcop_edge.runtime import geometry as G

from .presets import SynthPreset


@dataclass(frozen=True)
class CameraSpec:
    name: str
    mount_yaw: float  # radians, about body z (0 = forward, +pi/2 = left)
    pitch_down: float  # radians below the horizon
    width: int
    height: int
    hfov: float  # radians

    @property
    def K(self) -> np.ndarray:
        return G.intrinsics(self.width, self.height, self.hfov)


@dataclass(frozen=True)
class UavPose:
    position: tuple[float, float, float]  # world ENU metres of the body origin (= camera centre)
    yaw: float  # radians, heading of body x from world x (east), counter-clockwise
    pitch: float  # radians, nose down positive
    roll: float  # radians, right wing down positive

    @property
    def altitude(self) -> float:
        """Height above the ego grid's z = 0."""
        return self.position[2]

    def world_from_body(self) -> np.ndarray:
        return G.rigid(G.body_attitude(self.yaw, self.pitch, self.roll), np.asarray(self.position))

    def world_from_ego(self) -> np.ndarray:
        return G.world_from_ego(np.asarray(self.position), self.yaw)


@dataclass(frozen=True)
class CameraCalib:
    """One camera of one UAV at one frame."""

    K: np.ndarray  # [3, 3]
    cam_from_ego: np.ndarray  # [4, 4]
    ego_to_pixel: np.ndarray  # [4, 4]
    world_from_cam: np.ndarray  # [4, 4]


def rig_cameras(rig: str, preset: SynthPreset, rng: np.random.Generator) -> list[CameraSpec]:
    """The cameras of one UAV: `oblique` (one forward camera pitched 35–60° down, drawn per UAV) or
    `five` (front/left/back/right pitched 45° down and a nadir camera)."""
    w, h = preset.image_size[rig]
    if rig == "oblique":
        return [CameraSpec("front", 0.0, np.deg2rad(rng.uniform(35.0, 60.0)), w, h, np.deg2rad(preset.hfov_deg))]
    if rig == "five":
        f = np.deg2rad(preset.hfov_five_deg)
        sides = [("front", 0.0), ("left", np.pi / 2), ("back", np.pi), ("right", -np.pi / 2)]
        return [CameraSpec(n, y, np.deg2rad(45.0), w, h, f) for n, y in sides] + \
            [CameraSpec("bottom", 0.0, np.pi / 2, w, h, f)]
    raise ValueError(f"unknown rig {rig!r}; choose 'oblique' or 'five'")


def calibrate(pose: UavPose, cam: CameraSpec) -> CameraCalib:
    world_from_cam = pose.world_from_body() @ G.rigid(G.camera_mount(cam.mount_yaw, cam.pitch_down), np.zeros(3))
    cam_from_ego = G.invert_rigid(world_from_cam) @ pose.world_from_ego()
    K = cam.K
    return CameraCalib(K, cam_from_ego, G.ego_to_pixel(K, cam_from_ego), world_from_cam)


def swarm_poses(rng: np.random.Generator, focus: tuple[float, float], uavs: int, frames: int, rig: str,
                preset: SynthPreset) -> list[list[UavPose]]:
    """Poses [uav][frame]: UAVs on a ring 18–35 m around `focus`, oblique ones facing it, then
    drifting (0.3–1.5 m/s), yawing (±3°/s) and climbing or sinking a little between frames."""
    lo, hi = preset.altitude_range
    dt = preset.frame_dt
    phase = rng.uniform(0, 2 * np.pi)
    out = []
    for k in range(uavs):
        ang = phase + 2 * np.pi * k / uavs + rng.uniform(-0.3, 0.3)
        r = rng.uniform(18.0, 35.0)
        x, y = focus[0] + r * np.cos(ang), focus[1] + r * np.sin(ang)
        z = rng.uniform(lo, hi)
        if rig == "oblique":
            yaw = ang + np.pi + rng.uniform(-0.3, 0.3)  # look towards the focus
        else:
            yaw = rng.uniform(-np.pi, np.pi)
        speed, heading = rng.uniform(0.3, 1.5), rng.uniform(-np.pi, np.pi)
        vx, vy = speed * np.cos(heading), speed * np.sin(heading)
        yaw_rate, climb = np.deg2rad(rng.uniform(-3.0, 3.0)), rng.uniform(-0.5, 0.5)
        track = []
        for _ in range(frames):
            pitch, roll = np.deg2rad(rng.normal(0.0, 1.5, 2))
            track.append(UavPose((float(x), float(y), float(z)), float(_wrap(yaw)), float(pitch), float(roll)))
            x, y = x + vx * dt, y + vy * dt
            z = float(np.clip(z + climb * dt, lo, hi))
            yaw += yaw_rate * dt
        out.append(track)
    return out


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi
