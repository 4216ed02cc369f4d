"""The FastAPI app of `mcop-edge serve` (docs/ARCHITECTURE.md §6), created by `create_app(cfg)`: the model is
loaded and the MAVLink reader started in the lifespan; every error is a JSON `{"error", "detail"}`
with a 4xx (5xx only for a bug), and the daemon keeps serving.
"""

from __future__ import annotations

import json
import math
import threading
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass

import numpy as np
from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

import mcop_edge
from mcop_edge.runtime import codec, node
from mcop_edge.runtime.classes import CLASS_NAMES
from mcop_edge.runtime.collab import aggregate
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.images import ImageError, decode_image, fit_to_model, scale_intrinsics
from mcop_edge.runtime.manifest import ModelError
from mcop_edge.runtime.pipeline import UavState, encode_uav
from mcop_edge.runtime.pose import (
    Camera,
    VehiclePose,
    enu_flu_from_ned_frd,
    geodetic_to_enu,
    gimbal_body_from_camera,
    ned_euler_to_rotation,
    quaternion_to_rotation,
)
from mcop_edge.runtime.pose import ego_to_pixel as pose_ego_to_pixel
from mcop_edge.runtime.pose_buffer import PoseUnavailable

from .config import ServeConfig
from .metrics import Metrics
from .peers import BLOB_TYPE, HMAC_HEADER, REQUEST_TYPE, PeerClient, sign, verify
from .responses import FORMATS, prediction_body

MAX_REQUEST_BYTES = 1 << 20


class ApiError(Exception):
    def __init__(self, status: int, error: str, detail: str = "") -> None:
        self.status, self.error, self.detail = status, error, detail


@dataclass(frozen=True)
class Frame:
    time_us: int
    pose: VehiclePose
    state: UavState


class Daemon:
    """Everything one UAV's server holds: engine, pose source, latest frame, peers, metrics."""

    def __init__(self, cfg: ServeConfig) -> None:
        self.cfg = cfg
        self.engine: Engine | None = None
        self.pose_source = None
        self.latest: Frame | None = None
        self.lock = threading.Lock()
        self.peers = PeerClient(cfg.peers, cfg.swarm_key)
        self.started = time.time()
        m = self.metrics = Metrics()
        m.counter("mcop_requests_total", "HTTP requests by endpoint and status")
        m.histogram("mcop_stage_seconds", "latency per stage (encode, mask, peers, fuse, total)")
        m.counter("mcop_blob_bytes_sent_total", "bytes of MBEV blobs sent to peers")
        m.counter("mcop_blob_bytes_received_total", "bytes of MBEV blobs received from peers")
        m.counter("mcop_peer_answers_total", "peer answers by peer and status (ok, no_frame, timeout, error)")
        m.gauge("mcop_pose_age_seconds", "age of the newest MAVLink pose sample")

    def load(self) -> None:
        self.engine = Engine(self.cfg.models, EngineOptions(providers=self.cfg.providers,
                                                            intra_op_threads=self.cfg.threads,
                                                            allow_spinning=self.cfg.spinning))
        n = self.engine.manifest.num_cameras
        if len(self.cfg.cameras) != n:
            raise ModelError(f"the model has {n} camera(s) {list(self.engine.manifest.camera_names)}; "
                             f"the configuration describes {len(self.cfg.cameras)}")
        if self.cfg.mavlink:
            from .mavlink_pose import MavlinkConfig, MavlinkPoseSource

            self.pose_source = MavlinkPoseSource(MavlinkConfig(self.cfg.mavlink, origin=self.cfg.origin)).start()

    def close(self) -> None:
        if self.pose_source is not None:
            self.pose_source.close()
        self.peers.close()

    # ---- inputs -----------------------------------------------------------------------------------
    def pose_for(self, pose_json: str | None, time_us: int) -> VehiclePose:
        if pose_json:
            return parse_pose(pose_json, self.cfg.origin, time_us)
        if self.pose_source is None:
            raise ApiError(503, "no pose", "this daemon has no MAVLink source; send a `pose` field")
        try:
            return self.pose_source.pose_at(time_us / 1e6)
        except PoseUnavailable as e:
            raise ApiError(503, "no pose", f"{e}; send a `pose` field to override") from None

    def decode(self, uploads: list[bytes]) -> tuple[np.ndarray, list[np.ndarray]]:
        """The uploads as model-size RGB [N, H, W, 3] and each camera's intrinsics at that size."""
        man = self.engine.manifest
        if len(uploads) != man.num_cameras:
            raise ApiError(400, "wrong camera count",
                           f"the model takes {man.num_cameras} image(s) {list(man.camera_names)}, got {len(uploads)}")
        images, Ks = [], []
        for data, cc in zip(uploads, self.cfg.cameras):
            try:
                img = decode_image(data, max_bytes=int(self.cfg.max_upload_mb * 1e6))
            except ImageError as e:
                raise ApiError(413 if "limit" in str(e) else 400, "bad image", f"{cc.name}: {e}") from None
            native = scale_intrinsics(cc.intrinsics(), (cc.width, cc.height), (img.shape[1], img.shape[0]))
            img, K = fit_to_model(img, native, man.image_size)
            images.append(img)
            Ks.append(K)
        return np.stack(images), Ks

    def mount(self, cc, pose: VehiclePose) -> np.ndarray:
        """Body-from-camera [4, 4]: fixed, or from the gimbal's last GIMBAL_DEVICE_ATTITUDE_STATUS."""
        if not cc.gimbal:
            return cc.camera().body_from_camera
        gimbal = self.pose_source.gimbal if self.pose_source is not None else None
        if gimbal is None:
            raise ApiError(503, "no gimbal attitude", f"camera {cc.name!r} is on a gimbal that has not reported")
        _, q, flags = gimbal
        return gimbal_body_from_camera(q, flags, pose, cc.offset)

    def encode(self, uploads: list[bytes], pose_json: str | None, time_us: int) -> tuple[Frame, dict]:
        images, Ks = self.decode(uploads)
        pose = self.pose_for(pose_json, time_us)
        e2p = pose_ego_to_pixel(pose, [Camera(K, self.mount(cc, pose)) for K, cc in zip(Ks, self.cfg.cameras)])
        t0 = time.perf_counter()
        state = encode_uav(self.engine, images, e2p, pose.world_from_ego(), pose.altitude)
        ms = {"encode_and_mask": (time.perf_counter() - t0) * 1e3}
        self.metrics.observe("mcop_stage_seconds", ms["encode_and_mask"] / 1e3, stage="encode_and_mask")
        frame = Frame(time_us, pose, state)
        with self.lock:
            if self.latest is None or self.latest.time_us <= time_us:
                self.latest = frame
        return frame, ms

    # ---- collaboration ----------------------------------------------------------------------------
    def gather(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, list[dict], int]:
        """Ask every peer for the requested cells; (received, mask, per-peer report, bytes received)."""
        man = self.engine.manifest
        pose = frame.pose
        body = codec.encode_request(self.cfg.uav_id, frame.time_us, tuple(pose.position), pose.yaw, man.fingerprint,
                                    frame.state.request, self.cfg.byte_budget)
        t0 = time.perf_counter()
        answers = self.peers.ask_all(body, self.cfg.deadline_ms / 1e3)
        self.metrics.observe("mcop_stage_seconds", time.perf_counter() - t0, stage="peers")
        feats, cells, report, received_bytes = [], [], [], 0
        C, (Y, X) = man.bev_channels, man.bev.shape
        for a in answers:
            entry = {"peer": a.peer, "status": a.status, "ms": round(a.ms, 1), "bytes": len(a.blob)}
            if a.status == "ok":
                try:
                    blob = node.read_blob(a.blob, man, self.cfg.uav_id)
                    feats.append(blob.dense())
                    cells.append(blob.cells)
                    entry |= {"cells": int(blob.cells.sum()), "sender": blob.sender}
                    received_bytes += len(a.blob)
                    self.metrics.inc("mcop_blob_bytes_received_total", len(a.blob))
                except codec.CodecError as e:
                    entry |= {"status": "error", "detail": str(e)}
            elif a.detail:
                entry["detail"] = a.detail
            self.metrics.inc("mcop_peer_answers_total", peer=a.peer, status=entry["status"])
            report.append(entry)
        received, mask = aggregate(feats, cells, (C, Y, X))
        return received, mask, report, received_bytes

    def answer(self, body: bytes) -> bytes | None:
        """A peer's request → the blob of this UAV's latest frame (None: nothing fresh)."""
        man = self.engine.manifest
        Y, X = man.bev.shape
        try:
            req = codec.decode_request(body, max_cells=Y * X)
        except codec.CodecError as e:
            raise ApiError(400, "bad request message", str(e)) from None
        if req.fingerprint != bytes.fromhex(man.fingerprint)[: codec.FINGERPRINT_BYTES]:
            raise ApiError(409, "wrong fingerprint", "the requester runs another model; BEV features are not "
                                                     "comparable")
        if req.request.shape != (Y, X):
            raise ApiError(409, "wrong grid", f"requested a {req.request.shape} grid; this model's is {(Y, X)}")
        with self.lock:
            frame = self.latest
        if frame is None or abs(frame.time_us - req.time_us) > self.cfg.frame_tolerance_ms * 1e3:
            return None
        blob = node.answer(frame.state, frame.time_us, req, man, self.cfg.uav_id, self.cfg.value_dtype)
        self.metrics.inc("mcop_blob_bytes_sent_total", len(blob))
        return blob


def parse_pose(text: str, origin: tuple[float, float, float] | None, time_us: int) -> VehiclePose:
    """The request's `pose` JSON: position (`position` ENU m, or `lat`/`lon`/`alt` with a configured
    origin) and attitude (`attitude` {roll, pitch, yaw} rad or `quaternion` [w, x, y, z], both in
    MAVLink's NED/FRD convention)."""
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
    except (ValueError, TypeError, KeyError, json.JSONDecodeError) as e:
        raise ApiError(400, "bad pose", str(e)) from None
    return VehiclePose(p, enu_flu_from_ned_frd(R), time_us)


def create_app(cfg: ServeConfig, daemon: Daemon | None = None) -> FastAPI:
    """The app; the model loads in the lifespan unless `daemon` comes loaded (the CLI loads first,
    so that a bad model folder is a clear error before the server starts)."""
    daemon = daemon or Daemon(cfg)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if daemon.engine is None:
            daemon.load()
        yield
        daemon.close()

    app = FastAPI(title="mcop-edge", version=mcop_edge.__version__, lifespan=lifespan,
                  description="One UAV of a swarm: 3D semantic occupancy from its cameras, with its peers' help.")
    app.state.daemon = daemon
    for add in (_error_handlers, _status_routes, _frame_routes, _collab_routes):
        add(app, cfg, daemon)
    return app


def _error_handlers(app: FastAPI, cfg: ServeConfig, daemon: Daemon) -> None:
    """Every error is JSON {"error", "detail"}: 4xx for the client's, 500 only for a bug."""

    @app.exception_handler(ApiError)
    async def api_error(request: Request, e: ApiError):
        daemon.metrics.inc("mcop_requests_total", endpoint=request.url.path, status=e.status)
        return JSONResponse({"error": e.error, "detail": e.detail}, status_code=e.status)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, e: StarletteHTTPException):
        return JSONResponse({"error": str(e.detail), "detail": ""}, status_code=e.status_code)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError):
        return JSONResponse({"error": "bad request", "detail": str(e.errors())}, status_code=400)

    @app.exception_handler(Exception)
    async def bug(request: Request, e: Exception):
        return JSONResponse({"error": "internal error", "detail": f"{type(e).__name__}: {e}"}, status_code=500)


def _status_routes(app: FastAPI, cfg: ServeConfig, daemon: Daemon) -> None:
    """/healthz, /readyz, /v1/info, /metrics."""

    @app.get("/healthz")
    def healthz():
        return {"status": "ok"}

    @app.get("/readyz")
    def readyz():
        if daemon.engine is None:
            return JSONResponse({"ready": False, "reason": "model not loaded"}, status_code=503)
        if daemon.pose_source is not None:
            try:
                daemon.pose_source.pose_at()
            except PoseUnavailable as e:
                return JSONResponse({"ready": False, "reason": str(e)}, status_code=503)
        return {"ready": True, "pose": "mavlink" if daemon.pose_source else "from requests"}

    @app.get("/v1/info")
    def info():
        m = daemon.engine.manifest
        with daemon.lock:
            latest = daemon.latest
        return {"uav_id": cfg.uav_id, "version": mcop_edge.__version__, "peers": list(cfg.peers),
                "model": {"dir": cfg.models, "preset": m.preset, "precision": m.precision,
                          "fingerprint": m.fingerprint, "cameras": list(m.camera_names), "image_size": m.image_size,
                          "grid": list(m.grid.shape), "bev": list(m.bev.shape), "bev_channels": m.bev_channels,
                          "classes": list(CLASS_NAMES), "quality": m.quality.__dict__},
                "pose_source": daemon.pose_source.status() if daemon.pose_source else None,
                "latest_frame_us": latest.time_us if latest else None,
                "swarm_key": bool(cfg.swarm_key), "uptime_s": round(time.time() - daemon.started, 1)}

    @app.get("/metrics", response_class=PlainTextResponse)
    def metrics():
        if daemon.pose_source is not None:
            age = daemon.pose_source.status()["pose_age_s"]
            daemon.metrics.set("mcop_pose_age_seconds", float("nan") if age is None else age)
        return PlainTextResponse(daemon.metrics.render(), media_type="text/plain; version=0.0.4")


def _frame_routes(app: FastAPI, cfg: ServeConfig, daemon: Daemon) -> None:
    """/v1/frame (encode and keep for the peers) and /predict (encode, ask the peers, fuse, answer)."""

    @app.post("/v1/frame")
    async def frame(request: Request):
        images, fields = await form_parts(request, cfg)
        f, ms = await run_in_threadpool(daemon.encode, images, fields.get("pose"), time_of(fields))
        _ok(daemon, "/v1/frame")
        return {"uav_id": cfg.uav_id, "timestamp_us": f.time_us, "support_cells": int(f.state.support.sum()),
                "request_cells": int(f.state.request.sum()), "latency_ms": {k: round(v, 1) for k, v in ms.items()}}

    @app.post("/predict")
    async def predict(request: Request):
        t_start = time.perf_counter()
        images, fields = await form_parts(request, cfg)
        fmt = fields.get("format", "json")
        if fmt not in FORMATS:
            raise ApiError(400, "bad format", f"format must be json, npz or png, got {fmt!r}")
        collaborate = fields.get("collaborate", "true").lower() not in ("0", "false", "no", "off")
        f, ms = await run_in_threadpool(daemon.encode, images, fields.get("pose"), time_of(fields))
        man = daemon.engine.manifest
        if collaborate and cfg.peers:
            t0 = time.perf_counter()
            received, mask, report, nbytes = await run_in_threadpool(daemon.gather, f)
            ms["peers"] = (time.perf_counter() - t0) * 1e3
        else:  # nothing received: the same fusion graph predicts from the ego's own features
            (received, mask), report, nbytes = aggregate([], [], (man.bev_channels, *man.bev.shape)), [], 0
        t0 = time.perf_counter()
        out = await run_in_threadpool(daemon.engine.fuse, f.state.occ_feat, received, mask)
        ms["fuse"] = (time.perf_counter() - t0) * 1e3
        ms["total"] = (time.perf_counter() - t_start) * 1e3
        for k in ("fuse", "total"):
            daemon.metrics.observe("mcop_stage_seconds", ms[k] / 1e3, stage=k)
        _ok(daemon, "/predict")
        labels, conf = out["labels"], out["confidence"]
        summary = {"uav_id": cfg.uav_id, "timestamp_us": f.time_us, "collaborate": collaborate, "peers": report,
                   "bytes_received": nbytes, "received_cells": int(mask.sum()),
                   "latency_ms": {k: round(v, 1) for k, v in ms.items()}}
        body, media = prediction_body(fmt, summary, labels, conf, mask, f.state.request, f.state.support)
        headers = {} if fmt == "json" else {"X-MCOP-Summary": json.dumps(summary)}
        return Response(body, media_type=media, headers=headers)


def _collab_routes(app: FastAPI, cfg: ServeConfig, daemon: Daemon) -> None:
    """/v1/collab/request: a peer's request message → this UAV's blob."""

    @app.post("/v1/collab/request")
    async def collab_request(request: Request):
        if request.headers.get("content-type", "").split(";")[0] != REQUEST_TYPE:
            raise ApiError(415, "unsupported media type", f"send {REQUEST_TYPE}")
        body = await request.body()
        if len(body) > MAX_REQUEST_BYTES:
            raise ApiError(413, "request message too large", f"{len(body):,} bytes")
        if not verify(cfg.swarm_key, body, request.headers.get(HMAC_HEADER)):
            raise ApiError(401, "bad swarm key", f"missing or wrong {HMAC_HEADER}")
        blob = await run_in_threadpool(daemon.answer, body)
        _ok(daemon, "/v1/collab/request")
        if blob is None:
            return Response(status_code=204)
        return Response(blob, media_type=BLOB_TYPE, headers=sign(cfg.swarm_key, blob))


async def form_parts(request: Request, cfg: ServeConfig) -> tuple[list[bytes], dict[str, str]]:
    """The multipart upload: image files (each at most `max_upload_mb`) and text fields."""
    limit = int(cfg.max_upload_mb * 1e6)
    length = request.headers.get("content-length")
    # an absurd body is refused before reading it (the client may see the connection close);
    # a merely oversized image is read up to the limit and answered with a proper 413 below
    if length and length.isdigit() and int(length) > 8 * limit + MAX_REQUEST_BYTES:
        raise ApiError(413, "upload too large", f"{int(length):,} bytes; the limit is {cfg.max_upload_mb} MB "
                                                "per image")
    if not request.headers.get("content-type", "").startswith("multipart/form-data"):
        raise ApiError(415, "expected multipart/form-data", "send images as `-F images=@cam0.jpg`")
    try:
        form = await request.form(max_files=16, max_fields=32, max_part_size=limit + 1)
    except Exception as e:  # starlette's multipart errors
        raise ApiError(413 if "size" in str(e).lower() else 400, "bad multipart body", str(e)) from None
    images, fields = [], {}
    for key, value in form.multi_items():
        if key == "images":
            if isinstance(value, str):
                raise ApiError(400, "bad image", "`images` must be files")
            data = await value.read(limit + 1)  # never more than the limit in memory
            if len(data) > limit:
                raise ApiError(413, "upload too large", f"an image of {len(data):,} bytes; limit {limit:,}")
            images.append(data)
        elif isinstance(value, str):
            fields[key] = value
    if not images:
        raise ApiError(400, "no images", "send one `images` file per camera")
    return images, fields


def _ok(daemon: Daemon, path: str) -> None:
    daemon.metrics.inc("mcop_requests_total", endpoint=path, status=200)


def time_of(fields: dict) -> int:
    """`timestamp_us` of the form, or now."""
    text = fields.get("timestamp_us")
    if text is None:
        return int(time.time() * 1e6)
    if not text.isdigit() or int(text) >= 2**63:
        raise ApiError(400, "bad timestamp_us", f"must be microseconds since the epoch, got {text!r}")
    return int(text)
