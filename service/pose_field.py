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


class BadPose(ValueError):
    """A `pose` field that does not describe a pose."""


def parse_pose(text: str, origin: tuple[float, float, float] | None, time_us: int) -> VehiclePose:
    """Position (`position` ENU m, or `lat`/`lon`/`alt` with a configured origin) and attitude
    (`attitude` {roll, pitch, yaw} rad or `quaternion` [w, x, y, z], both in MAVLink's NED/FRD
    convention)."""
    try:
        d = json.loads(text)
        if not isinstance(d, dict):
            raise ValueError("expected a JSON object")
        if "position" in d:
            p = np.array([float(v) for v in d["position"]])
            if p.shape != (3,):
                raise ValueError("position must be [x, y, z]")
        elif {"lat", "lon", "alt"} <= d.keys():
            if origin is None:
                raise ValueError("lat/lon/alt needs the daemon's `origin` setting")
            p = geodetic_to_enu(float(d["lat"]), float(d["lon"]), float(d["alt"]), origin)
        else:
            raise ValueError("give `position` [x, y, z] (ENU m) or `lat`, `lon`, `alt`")
        if "quaternion" in d:
            q = [float(v) for v in d["quaternion"]]
            if len(q) != 4 or not math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-2):
                raise ValueError("quaternion must be a unit [w, x, y, z]")
            R = quaternion_to_rotation(q)
        elif "attitude" in d:
            a = d["attitude"]
            R = ned_euler_to_rotation(float(a.get("roll", 0.0)), float(a.get("pitch", 0.0)), float(a["yaw"]))
        else:
            raise ValueError("give `attitude` {roll, pitch, yaw} or `quaternion`")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise ValueError("pose contains NaN or infinity")
        if p[2] <= 0:
            raise ValueError(f"the UAV must be above the ground plane, got z = {p[2]}")
    except (ValueError, TypeError, KeyError, AttributeError) as e:  # JSONDecodeError is a ValueError
        raise BadPose(str(e)) from None
    return VehiclePose(p, enu_flu_from_ned_frd(R), time_us)
