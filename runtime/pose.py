"""Vehicle pose as an autopilot reports it (MAVLink: NED position, FRD body, attitude as Euler angles
or quaternion, geodetic position) converted to this project's frames (runtime/geometry.py: world
ENU, body FLU, ego grid, OpenCV camera), and the cameras' `ego_to_pixel` from pose and mount.
Pure functions, numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import geometry as G

# NED ↔ ENU (a proper rotation swaps x/y and flips z) and FRD ↔ FLU (flip y and z)
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_FROM_FRD = np.diag([1.0, -1.0, -1.0])
# the optical axes in a gimbal's FRD frame (x forward = the optical axis): x_opt = y, y_opt = z, z_opt = x
FRD_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3

GIMBAL_YAW_LOCK, GIMBAL_YAW_IN_VEHICLE_FRAME, GIMBAL_YAW_IN_EARTH_FRAME = 16, 32, 64


@dataclass(frozen=True)
class VehiclePose:
    """The vehicle in the shared world frame: position ENU [3] m, world-from-body (FLU) rotation."""

    position: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    time_us: int = 0

    @property
    def yaw(self) -> float:
        """Heading of the body x axis projected on the ground, rad counter-clockwise from east."""
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))

    @property
    def altitude(self) -> float:
        """Height above the world's z = 0 (the ego grid's z = 0)."""
        return float(self.position[2])

    def world_from_body(self) -> np.ndarray:
        return G.rigid(self.rotation, self.position)

    def world_from_ego(self) -> np.ndarray:
        return G.world_from_ego(self.position, self.yaw)


@dataclass(frozen=True)
class Camera:
    """A camera on the vehicle: intrinsics K [3, 3] at the model's image size, and its pose in the
    body (FLU) frame. A fixed mount is given by `camera_mount(yaw, pitch_down)`; a gimbal's
    rotation changes per frame (`gimbal_body_from_camera`)."""

    K: np.ndarray
    body_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))  # [4, 4]

    @staticmethod
    def fixed(K: np.ndarray, yaw: float = 0.0, pitch_down: float = np.pi / 4,
              offset_flu: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Camera:
        return Camera(np.asarray(K, dtype=np.float64), G.rigid(G.camera_mount(yaw, pitch_down), np.asarray(offset_flu)))


# ---- attitude ---------------------------------------------------------------------------------
def quaternion_to_rotation(q: tuple[float, float, float, float]) -> np.ndarray:
    """Rotation [3, 3] of a unit quaternion (w, x, y, z) (Hamilton, active), normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a rotation [3, 3]."""
    m = np.asarray(R, dtype=np.float64)
    t = np.trace(m)
    candidates = [t, m[0, 0], m[1, 1], m[2, 2]]
    i = int(np.argmax(candidates))
    if i == 0:
        w = np.sqrt(1.0 + t) / 2
        q = [w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)]
    else:
        j, k = (i % 3) + 1, ((i + 1) % 3) + 1  # the cyclic successors of axis i (1-based x, y, z)
        a, b, c = i - 1, j - 1, k - 1
        v = np.sqrt(1.0 + m[a, a] - m[b, b] - m[c, c]) / 2
        q = [0.0] * 4
        q[0] = (m[c, b] - m[b, c]) / (4 * v)
        q[i], q[j], q[k] = v, (m[a, b] + m[b, a]) / (4 * v), (m[a, c] + m[c, a]) / (4 * v)
    q = np.array(q)
    return q if q[0] >= 0 else -q


def slerp(q0: np.ndarray, q1: np.ndarray, f: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions, f in [0, 1], along the shorter arc."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:  # nearly equal: linear is exact enough and avoids dividing by sin ≈ 0
        q = q0 + f * (q1 - q0)
    else:
        theta = np.arccos(d)
        q = (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


def ned_euler_to_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """NED-from-FRD rotation of MAVLink ATTITUDE angles (Z-Y-X: yaw clockwise from north, pitch nose
    up, roll right wing down)."""
    return G.rot_z(yaw) @ G.rot_y(pitch) @ G.rot_x(roll)


def enu_flu_from_ned_frd(R_ned_frd: np.ndarray) -> np.ndarray:
    """World(ENU)-from-body(FLU) rotation of a NED-from-FRD attitude."""
    return ENU_FROM_NED @ R_ned_frd @ FLU_FROM_FRD


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """A NED vector (north, east, down) in ENU (east, north, up)."""
    v = np.asarray(v_ned, dtype=np.float64)
    return np.array([v[..., 1], v[..., 0], -v[..., 2]]).T if v.ndim > 1 else np.array([v[1], v[0], -v[2]])


# ---- position ---------------------------------------------------------------------------------
def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.array([(n + alt_m) * np.cos(lat) * np.cos(lon), (n + alt_m) * np.cos(lat) * np.sin(lon),
                     (n * (1 - WGS84_E2) + alt_m) * np.sin(lat)])


def geodetic_to_enu(lat_deg: float, lon_deg: float, alt_m: float,
                    origin: tuple[float, float, float]) -> np.ndarray:
    """ENU metres of a WGS-84 point in the local tangent plane at `origin` (lat°, lon°, alt m)."""
    lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    d = geodetic_to_ecef(lat_deg, lon_deg, alt_m) - geodetic_to_ecef(*origin)
    sl, cl, sp, cp = np.sin(lon0), np.cos(lon0), np.sin(lat0), np.cos(lat0)
    R = np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])
    return R @ d


def enu_to_geodetic(enu: np.ndarray, origin: tuple[float, float, float]) -> tuple[float, float, float]:
    """(lat°, lon°, alt m) of ENU metres in the tangent plane at `origin` (inverse of `geodetic_to_enu`)."""
    lat0, lon0 = np.radians(origin[0]), np.radians(origin[1])
    sl, cl, sp, cp = np.sin(lon0), np.cos(lon0), np.sin(lat0), np.cos(lat0)
    R = np.array([[-sl, cl, 0.0], [-sp * cl, -sp * sl, cp], [cp * cl, cp * sl, sp]])
    x, y, z = geodetic_to_ecef(*origin) + R.T @ np.asarray(enu, dtype=np.float64)
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - WGS84_E2))
    for _ in range(5):  # fixed-point iteration converges to < 1 mm in a few steps at these altitudes
        n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1 - WGS84_E2 * n / (n + alt)))
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return float(np.degrees(lat)), float(np.degrees(lon)), float(p / np.cos(lat) - n)


# ---- cameras ----------------------------------------------------------------------------------
def gimbal_body_from_camera(q_gimbal: tuple[float, float, float, float], flags: int, vehicle: VehiclePose,
                            offset_flu: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Body(FLU)-from-camera(optical) [4, 4] of a camera on a gimbal reporting MAVLink
    GIMBAL_DEVICE_ATTITUDE_STATUS: `q_gimbal` (w, x, y, z) of the gimbal's FRD frame (x = optical
    axis) relative to NED (earth frame) or to NED turned to the vehicle's heading (vehicle frame)."""
    R = quaternion_to_rotation(q_gimbal)
    earth = flags & GIMBAL_YAW_IN_EARTH_FRAME or (not flags & GIMBAL_YAW_IN_VEHICLE_FRAME and flags & GIMBAL_YAW_LOCK)
    if not earth:  # yaw relative to the vehicle heading; roll and pitch relative to the horizon
        R = G.rot_z(np.pi / 2 - vehicle.yaw) @ R  # NED heading = 90° − ENU yaw
    world_from_cam = ENU_FROM_NED @ R @ FRD_FROM_OPTICAL
    return G.rigid(vehicle.rotation.T @ world_from_cam, np.asarray(offset_flu, dtype=np.float64))


def cam_from_ego(pose: VehiclePose, camera: Camera) -> np.ndarray:
    """Camera(optical)-from-ego [4, 4]."""
    return G.invert_rigid(pose.world_from_body() @ camera.body_from_camera) @ pose.world_from_ego()


def rig_ego_to_pixel(pose: VehiclePose, cameras: list[Camera]) -> np.ndarray:
    """float32 [N, 4, 4] `ego_to_pixel` of each camera (the encoder graph's input)."""
    return np.array([G.ego_to_pixel(c.K, cam_from_ego(pose, c)) for c in cameras], dtype=np.float32)


def pose_from_mavlink(roll: float, pitch: float, yaw: float, north: float, east: float, down: float,
                      time_us: int = 0, q: tuple[float, float, float, float] | None = None) -> VehiclePose:
    """A VehiclePose from ATTITUDE (or ATTITUDE_QUATERNION `q`) and LOCAL_POSITION_NED."""
    R = quaternion_to_rotation(q) if q is not None else ned_euler_to_rotation(roll, pitch, yaw)
    return VehiclePose(ned_to_enu(np.array([north, east, down])), enu_flu_from_ned_frd(R), time_us)
