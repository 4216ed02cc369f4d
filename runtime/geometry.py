"""Pure geometry: rotations, rigid transforms, camera mounts and the `ego_to_pixel` projection.

Frames (docs/ARCHITECTURE.md §2): world ENU; ego = UAV ground projection, x along heading (yaw only), y left,
z up; body FLU (x forward, y left, z up); camera OpenCV optical (x right, y down, z forward).
Pixel centres sit at integer pixel coordinates (OpenCV convention).
"""

from __future__ import annotations

import numpy as np


def rot_x(angle: float) -> np.ndarray:
    """Rotation about +x by `angle` radians [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Rotation about +y by `angle` radians [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Rotation about +z by `angle` radians [3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4×4 homogeneous transform from a rotation [3, 3] and a translation [3]."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    return rigid(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4×4 rigid transform to points [..., 3]."""
    return points @ T[:3, :3].T + T[:3, 3]


def world_from_ego(position_world: np.ndarray, yaw: float) -> np.ndarray:
    """Ego frame pose in the world [4, 4]: origin below the UAV on z = 0, rotated by yaw about z."""
    return rigid(rot_z(yaw), np.array([position_world[0], position_world[1], 0.0]))


def body_attitude(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World-from-body rotation [3, 3] of an FLU body: yaw about z, then pitch about y (nose down
    positive), then roll about x (right wing down positive)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def camera_mount(yaw: float, pitch_down: float) -> np.ndarray:
    """Body(FLU)-from-camera(optical) rotation [3, 3] of a camera looking along body yaw `yaw`,
    tilted `pitch_down` radians below the horizon (pi/2 looks straight down)."""
    c, s = np.cos(pitch_down), np.sin(pitch_down)
    forward = np.array([c, 0.0, -s])  # optical z
    right = np.array([0.0, -1.0, 0.0])  # optical x
    down = np.cross(forward, right)  # optical y = z × x
    return rot_z(yaw) @ np.stack([right, down, forward], axis=1)


def intrinsics(width: int, height: int, hfov: float) -> np.ndarray:
    """Pinhole K [3, 3] with square pixels, horizontal field of view `hfov` radians, centred."""
    f = (width / 2.0) / np.tan(hfov / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def ego_to_pixel(K: np.ndarray, cam_from_ego: np.ndarray) -> np.ndarray:
    """BEVFormer-style `lidar2img` [4, 4] = pad(K) · cam_from_ego; maps [x, y, z, 1] to [u·d, v·d, d, 1]."""
    P = np.eye(4)
    P[:3, :3] = K
    return P @ cam_from_ego


def project(ego_to_pix: np.ndarray, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [..., 2] and optical depth [...] of ego points [..., 3]."""
    h = points_ego @ ego_to_pix[:3, :3].T + ego_to_pix[:3, 3]
    depth = h[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[..., :2] / depth[..., None]
    return uv, depth


def pixel_rays(K: np.ndarray, width: int, height: int, supersample: int = 1) -> np.ndarray:
    """Unit ray directions in the camera frame [height·s, width·s, 3] through pixel (sub-)centres."""
    s = supersample
    u = (np.arange(width * s) + 0.5) / s - 0.5
    v = (np.arange(height * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    d = pix @ np.linalg.inv(K).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def rotation_from_quaternion(q) -> np.ndarray:
    """Rotation [3, 3] of a quaternion (w, x, y, z), the order of nuScenes' tables and COLMAP's
    `qvec`; normalised first. ValueError for a zero or non-finite quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a rotation quaternion: {list(q)}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def attitude_of(world_from_body: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) radians of a world-from-body rotation [3, 3] (or the rotation of a 4×4):
    the inverse of `body_attitude`, pitch in [-pi/2, pi/2]."""
    R = np.asarray(world_from_body, dtype=np.float64)[:3, :3]
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    return float(np.arctan2(R[1, 0], R[0, 0])), pitch, float(np.arctan2(R[2, 1], R[2, 2]))


def camera_heading(world_from_cam: np.ndarray) -> float:
    """Yaw (from east, counter-clockwise) a camera faces: its optical axis projected on the ground,
    or, for a camera looking nearly straight down, the image's up direction (-y) projected."""
    R = np.asarray(world_from_cam, dtype=np.float64)[:3, :3]
    forward = R[:, 2]
    if np.hypot(forward[0], forward[1]) < 0.1:
        forward = -R[:, 1]
    return float(np.arctan2(forward[1], forward[0]))
