"""Configuration of `mcop-edge serve`: one frozen dataclass, filled from a TOML file, then
environment variables (`MCOP_EDGE_<FIELD>`), then command-line flags (each later source wins).

    models = "models/zoo/tiny"
    uav_id = 1
    port = 8101
    mavlink = "udpin:127.0.0.1:14551"
    origin = [47.397742, 8.545594, 488.0]
    peers = ["http://127.0.0.1:8102"]
    [[cameras]]
    name = "front"
    hfov_deg = 80.0                  # or K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] at width × height
    width = 256
    height = 128
    pitch_down_deg = 45.0
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.pose import Camera

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10 (Ubuntu 22.04 / JetPack 6 companions)
    import tomli as tomllib

ENV_PREFIX = "MCOP_EDGE_"


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class CameraConfig:
    """A camera at its native resolution: intrinsics from `hfov_deg` (square pixels, centred) or
    from `K`, and its fixed mount on the body (FLU): yaw (0 forward, 90 left), pitch below the
    horizon, offset in metres."""

    name: str = "front"
    width: int = 256
    height: int = 128
    hfov_deg: float | None = 80.0
    K: tuple[tuple[float, ...], ...] | None = None
    yaw_deg: float = 0.0
    pitch_down_deg: float = 45.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gimbal: bool = False  # on the gimbal that reports GIMBAL_DEVICE_ATTITUDE_STATUS (then yaw/pitch are unused)

    def intrinsics(self) -> np.ndarray:
        if self.K is not None:
            return np.array(self.K, dtype=np.float64)
        return G.intrinsics(self.width, self.height, math.radians(self.hfov_deg))

    def camera(self) -> Camera:
        return Camera.fixed(self.intrinsics(), math.radians(self.yaw_deg), math.radians(self.pitch_down_deg),
                            self.offset)


@dataclass(frozen=True)
class ServeConfig:
    models: str = "models/zoo/tiny"
    uav_id: int = 1
    host: str = "127.0.0.1"
    port: int = 8101
    mavlink: str | None = None  # pymavlink URL; without it every request must carry a pose
    origin: tuple[float, float, float] | None = None  # geodetic world origin (lat°, lon°, alt m)
    peers: tuple[str, ...] = ()
    deadline_ms: float = 150.0  # how long /predict waits for all peers together
    frame_tolerance_ms: float = 1000.0  # a peer answers from its latest frame if this close to the request's time
    swarm_key: str | None = None  # shared secret: HMAC-SHA256 on collaboration messages
    value_dtype: str = "fp16"  # of the blobs this UAV sends
    byte_budget: int | None = None  # asked of peers per blob
    max_upload_mb: float = 20.0
    threads: int = 0  # onnxruntime intra-op threads (0: its default)
    thread_pool: str = "shared"  # shared: one pool for the three graphs; per_session: one pool each
    spinning: bool = True  # per_session pools: threads spin after a run (onnxruntime's default)
    providers: tuple[str, ...] = ("CPUExecutionProvider",)  # or "openvino" (the openvino extra)
    cameras: tuple[CameraConfig, ...] = field(default_factory=lambda: (CameraConfig(),))

    def __post_init__(self) -> None:
        if not 0 <= self.uav_id < 65536:
            raise ConfigError(f"uav_id must be in 0..65535, got {self.uav_id}")
        if not 0 < self.port < 65536:
            raise ConfigError(f"port must be in 1..65535, got {self.port}")
        if self.deadline_ms <= 0 or self.frame_tolerance_ms <= 0 or self.max_upload_mb <= 0:
            raise ConfigError("deadline_ms, frame_tolerance_ms and max_upload_mb must be positive")
        if self.thread_pool not in ("shared", "per_session"):
            raise ConfigError(f"thread_pool must be shared or per_session, got {self.thread_pool!r}")
        if self.value_dtype not in ("fp16", "int8"):
            raise ConfigError(f"value_dtype must be fp16 or int8, got {self.value_dtype!r}")
        if self.byte_budget is not None and self.byte_budget < 40:
            raise ConfigError(f"byte_budget must be at least 40 bytes (an empty blob), got {self.byte_budget}")
        for p in self.peers:
            if not p.startswith(("http://", "https://")):
                raise ConfigError(f"peer {p!r} is not an http(s) URL")
        if not self.cameras:
            raise ConfigError("at least one camera is needed")


def load_config(path: str | None = None, env: dict[str, str] | None = None, **flags) -> ServeConfig:
    """TOML file, then MCOP_EDGE_* environment variables, then `flags` (None values are ignored)."""
    values: dict = {}
    if path:
        try:
            values.update(tomllib.loads(Path(path).read_text()))
        except OSError as e:
            raise ConfigError(f"cannot read config {path}: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config {path} is not valid TOML: {e}") from None
    names = {f.name: f for f in dataclasses.fields(ServeConfig)}
    for key, text in (os.environ if env is None else env).items():
        if key.startswith(ENV_PREFIX) and key[len(ENV_PREFIX):].lower() in names:
            values[key[len(ENV_PREFIX):].lower()] = _from_env(key[len(ENV_PREFIX):].lower(), text)
    values.update({k: v for k, v in flags.items() if v is not None})
    unknown = set(values) - set(names)
    if unknown:
        raise ConfigError(f"unknown setting(s) {sorted(unknown)}; known: {sorted(names)}")
    try:
        cams = values.get("cameras")
        if cams is not None:
            values["cameras"] = tuple(c if isinstance(c, CameraConfig) else CameraConfig(**_tuples(c)) for c in cams)
        for k in ("peers", "providers"):
            if k in values:
                values[k] = tuple(values[k])
        if values.get("origin") is not None:
            values["origin"] = tuple(float(v) for v in values["origin"])
            if len(values["origin"]) != 3:
                raise ConfigError("origin must be [lat, lon, alt]")
        return ServeConfig(**values)
    except TypeError as e:
        raise ConfigError(f"bad setting: {e}") from None


def _tuples(d: dict) -> dict:
    out = dict(d)
    if "K" in out and out["K"] is not None:
        out["K"] = tuple(tuple(float(v) for v in row) for row in out["K"])
    if "offset" in out:
        out["offset"] = tuple(float(v) for v in out["offset"])
    return out


def _from_env(name: str, text: str):
    if name in ("peers", "providers"):
        return tuple(p for p in text.split(",") if p)
    if name == "origin":
        return tuple(float(v) for v in text.split(","))
    if name in ("uav_id", "port", "threads", "byte_budget"):
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{ENV_PREFIX}{name.upper()} must be an integer, got {text!r}") from None
    if name in ("deadline_ms", "frame_tolerance_ms", "max_upload_mb"):
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{ENV_PREFIX}{name.upper()} must be a number, got {text!r}") from None
    if name == "spinning":
        if text.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
            raise ConfigError(f"{ENV_PREFIX}SPINNING must be true or false, got {text!r}")
        return text.lower() in ("1", "true", "yes", "on")
    if name == "cameras":
        raise ConfigError("cameras can be set in the TOML file only")
    return text
