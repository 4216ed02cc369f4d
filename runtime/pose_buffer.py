"""A short time-stamped history of the vehicle's attitude and position, and the pose at an image's
timestamp interpolated from it (slerp for attitude, linear for position). Attitude and position
arrive in separate messages at separate rates, so each has its own track. Past the newest sample
(an image taken after the last message) the newest sample is held, not extrapolated, for up to
`hold_s`: the same limit as the pose's staleness in the MAVLink source, one setting
(`pose_stale_s`). Thread-safe: one
writer (the MAVLink reader thread), any number of readers.

Also the mapping of the autopilot's `time_boot_ms` to local wall-clock time.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque

import numpy as np

from .pose import VehiclePose, quaternion_to_rotation, rotation_to_quaternion, slerp


class PoseUnavailable(LookupError):
    """No pose for the asked time: nothing received yet, the link went stale, or the time is outside the buffer."""


class BootClock:
    """Maps autopilot boot time (ms) to local time (s). The offset is the smallest (local arrival −
    boot stamp) seen over the recent messages, the one with the least transport delay; a boot time
    that goes backwards by more than a second (an autopilot reboot) starts over."""

    def __init__(self, window: int = 200) -> None:
        self.offsets: deque[float] = deque(maxlen=window)
        self.last_boot_s = -1.0

    def to_local(self, time_boot_ms: int, arrival_s: float) -> float:
        boot_s = time_boot_ms / 1000.0
        if boot_s < self.last_boot_s - 1.0:
            self.offsets.clear()
        self.last_boot_s = boot_s
        self.offsets.append(arrival_s - boot_s)
        return boot_s + min(self.offsets)

    def offset(self) -> float | None:
        return min(self.offsets) if self.offsets else None


class PoseBuffer:
    def __init__(self, horizon_s: float = 5.0, hold_s: float = 1.0) -> None:
        self.horizon_s = horizon_s
        self.hold_s = hold_s  # how far past the newest (or before the oldest) sample that sample is held
        self._lock = threading.Lock()
        self._att_t: list[float] = []
        self._att_q: list[np.ndarray] = []
        self._pos_t: list[float] = []
        self._pos_p: list[np.ndarray] = []

    def add_attitude(self, t: float, rotation: np.ndarray) -> None:
        """World(ENU)-from-body(FLU) rotation at local time t (s)."""
        with self._lock:
            _insert(self._att_t, self._att_q, t, rotation_to_quaternion(rotation), self.horizon_s)

    def add_position(self, t: float, position_enu: np.ndarray) -> None:
        with self._lock:
            _insert(self._pos_t, self._pos_p, t, np.asarray(position_enu, dtype=np.float64), self.horizon_s)

    def rates_hz(self, window_s: float = 2.0) -> dict[str, float | None]:
        """Attitude and position samples per second over the newest `window_s` of their own
        timestamps (the autopilot's clock, mapped), so a slow reader does not change the figure;
        None with fewer than two samples."""
        with self._lock:
            return {"attitude": _rate(self._att_t, window_s), "position": _rate(self._pos_t, window_s)}

    def latest_time(self) -> float | None:
        """Local time of the older of the two newest samples (when a full pose was last known)."""
        with self._lock:
            if not self._att_t or not self._pos_t:
                return None
            return min(self._att_t[-1], self._pos_t[-1])

    def pose_at(self, t: float) -> VehiclePose:
        with self._lock:
            q = _interpolate(self._att_t, self._att_q, t, self.hold_s, "attitude", slerp)
            p = _interpolate(self._pos_t, self._pos_p, t, self.hold_s, "position",
                             lambda a, b, f: a + f * (b - a))
        return VehiclePose(p, quaternion_to_rotation(q), int(round(t * 1e6)))


def _rate(times: list[float], window: float) -> float | None:
    recent = times[bisect.bisect_left(times, times[-1] - window):] if times else []
    span = recent[-1] - recent[0] if len(recent) > 1 else 0.0
    return (len(recent) - 1) / span if span > 0 else None


def _insert(times: list[float], values: list, t: float, v, horizon: float) -> None:
    i = bisect.bisect_right(times, t)
    times.insert(i, t)
    values.insert(i, v)
    cut = bisect.bisect_left(times, times[-1] - horizon)
    if cut:
        del times[:cut], values[:cut]


def _interpolate(times: list[float], values: list, t: float, hold: float, what: str, mix):
    if not times:
        raise PoseUnavailable(f"no {what} received yet")
    if t > times[-1] + hold:
        raise PoseUnavailable(f"the newest {what} is {t - times[-1]:.2f} s older than the asked time "
                              f"(held for at most {hold} s)")
    if t < times[0] - hold:
        raise PoseUnavailable(f"asked time is {times[0] - t:.2f} s before the oldest buffered {what}")
    i = bisect.bisect_left(times, t)
    if i == 0:
        return values[0]
    if i == len(times):
        return values[-1]
    t0, t1 = times[i - 1], times[i]
    f = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
    return mix(values[i - 1], values[i], f)
