"""The `pose` field of a /predict or /v1/frame upload: the vehicle pose as JSON, for a daemon
without MAVLink or to override it (docs/SERVE.md, "Pose")."""

from __future__ import annotations

import json
import math

import numpy as np

from mcop_edge.runtime.pose import (
    VehiclePose,
    enu_flu_from_ned_frd,
    geodetic_to_enu,
    ned_euler_to_rotation,
    quaternion_to_rotation,
)

MAX_POSE_CHARS = 4096
MAX_HORIZONTAL_M = 1e6  # |x|, |y| of the world position (1,000 km from the origin)
MAX_ALTITUDE_M = 1e4


class BadPose(ValueError):
    """A `pose` field that does not describe a pose."""


def parse_pose(text: str, origin: tuple[float, float, float] | None, time_us: int) -> VehiclePose:
    """Position (`position` ENU m, or `lat`/`lon`/`alt` with a configured origin) and attitude
    (`attitude` {roll, pitch, yaw} rad or `quaternion` [w, x, y, z], both in MAVLink's NED/FRD
    convention). Numbers must be JSON numbers (not strings or booleans), finite and in range."""
    if len(text) > MAX_POSE_CHARS:
        raise BadPose(f"a pose of {len(text):,} characters; at most {MAX_POSE_CHARS:,}")
    try:
        d = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, a 5,000-digit int, deep nesting
        raise BadPose(f"not JSON: {str(e)[:100] or type(e).__name__}") from None
    if not isinstance(d, dict):
        raise BadPose("expected a JSON object")
    if "position" in d:
        p = np.array(_numbers(d["position"], 3, "position"))
    elif {"lat", "lon", "alt"} <= d.keys():
        if origin is None:
            raise BadPose("lat/lon/alt needs the daemon's `origin` setting")
        lat, lon, alt = (_number(d[k], k) for k in ("lat", "lon", "alt"))
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise BadPose(f"lat must be in -90..90 and lon in -180..180, got {lat}, {lon}")
        p = geodetic_to_enu(lat, lon, alt, origin)
    else:
        raise BadPose("give `position` [x, y, z] (ENU m) or `lat`, `lon`, `alt`")
    if "quaternion" in d:
        q = _numbers(d["quaternion"], 4, "quaternion")
        if not math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-2):
            raise BadPose("quaternion must be a unit [w, x, y, z]")
        R = quaternion_to_rotation(q)
    elif "attitude" in d:
        a = d["attitude"]
        if not isinstance(a, dict) or "yaw" not in a:
            raise BadPose("attitude must be an object {roll, pitch, yaw} (radians)")
        R = ned_euler_to_rotation(*(_number(a.get(k, 0.0), f"attitude.{k}") for k in ("roll", "pitch", "yaw")))
    else:
        raise BadPose("give `attitude` {roll, pitch, yaw} or `quaternion`")
    out_of_range = position_out_of_range(p)
    if out_of_range:
        raise BadPose(out_of_range)
    return VehiclePose(p, enu_flu_from_ned_frd(R), time_us)


def position_out_of_range(p: np.ndarray) -> str | None:
    """Why a world position (ENU m) cannot be a UAV's, from any source; None when it can."""
    if not np.all(np.isfinite(p)):
        return "the position contains NaN or infinity"
    if not (abs(p[0]) <= MAX_HORIZONTAL_M and abs(p[1]) <= MAX_HORIZONTAL_M):
        return f"the position must be within {MAX_HORIZONTAL_M:.0e} m of the origin, got {p[:2].tolist()}"
    if not 0 < p[2] <= MAX_ALTITUDE_M:
        return f"the UAV must be above the ground plane and below {MAX_ALTITUDE_M:.0e} m, got z = {p[2]}"
    return None


def _number(v, name: str) -> float:
    """A JSON number as a finite float (not a bool, a string or an integer too large for a float)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BadPose(f"{name} must be a number, got {json.dumps(v)[:40]}")
    try:
        f = float(v)
    except OverflowError:
        raise BadPose(f"{name} is out of range") from None
    if not math.isfinite(f):
        raise BadPose(f"{name} must be finite")
    return f


def _numbers(v, n: int, name: str) -> list[float]:
    if not isinstance(v, list) or len(v) != n:
        raise BadPose(f"{name} must be a list of {n} numbers")
    return [_number(x, f"{name}[{i}]") for i, x in enumerate(v)]
