"""The HTTP face of `mcop-edge serve` (docs/ARCHITECTURE.md §6): `create_app(cfg)` builds a FastAPI
app around a `Daemon` (service/daemon.py). Each route parses its request, calls the daemon and
renders the result. Every error is a JSON `{"error", "detail"}`: the daemon's and the node's typed
errors map to 4xx/503 through `ERRORS`, 500 is left for a bug, and the daemon keeps serving.
"""

from __future__ import annotations

import json
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

import mcop_edge
from mcop_edge.runtime.images import ImageError, ImageTooLarge
from mcop_edge.runtime.node import MessageError, WrongGrid, WrongModel

from .config import ServeConfig
from .daemon import Daemon, NoGimbal, NoPose, Prediction, WrongCameraCount
from .peers import BLOB_TYPE, HMAC_HEADER, REQUEST_TYPE, sign, verify
from .pose_field import BadPose
from .responses import FORMATS, prediction_body

MAX_REQUEST_BYTES = 1 << 20  # of a peer's request message
MAX_FIELD_BYTES = 64 * 1024  # of a text field of an upload (pose, format, timestamp_us, collaborate)
MAX_FILES, MAX_FIELDS = 16, 32

# the typed errors from below → (HTTP status, "error"); a subclass's entry wins over its base's
ERRORS: dict[type[Exception], tuple[int, str]] = {
    ImageTooLarge: (413, "bad image"),
    ImageError: (400, "bad image"),
    WrongCameraCount: (400, "wrong camera count"),
    BadPose: (400, "bad pose"),
    NoPose: (503, "no pose"),
    NoGimbal: (503, "no gimbal attitude"),
    MessageError: (400, "bad request message"),
    WrongModel: (409, "wrong fingerprint"),
    WrongGrid: (409, "wrong grid"),
}


class ApiError(Exception):
    """An error of the HTTP request itself (its headers, body or fields)."""

    def __init__(self, status: int, error: str, detail: str = "") -> None:
        self.status, self.error, self.detail = status, error, detail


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
        add(app, daemon)
    return app


def _error_handlers(app: FastAPI, daemon: Daemon) -> None:
    def reply(request: Request, status: int, error: str, detail: str) -> JSONResponse:
        daemon.metrics.inc("mcop_requests_total", endpoint=request.url.path, status=status)
        return JSONResponse({"error": error, "detail": detail}, status_code=status)

    async def typed(request: Request, e: Exception):
        status, error = next(ERRORS[t] for t in type(e).__mro__ if t in ERRORS)
        return reply(request, status, error, str(e))

    for kind in ERRORS:
        app.add_exception_handler(kind, typed)

    @app.exception_handler(ApiError)
    async def api_error(request: Request, e: ApiError):
        return reply(request, e.status, e.error, e.detail)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, e: StarletteHTTPException):
        return reply(request, e.status_code, str(e.detail), "")

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, e: RequestValidationError):
        return reply(request, 400, "bad request", str(e.errors()))

    @app.exception_handler(Exception)
    async def bug(request: Request, e: Exception):
        return reply(request, 500, "internal error", f"{type(e).__name__}: {e}")


def _status_routes(app: FastAPI, daemon: Daemon) -> None:
    @app.get("/healthz")
    def healthz():
        return {"status": "ok"}

    @app.get("/readyz")
    def readyz():
        reason = daemon.not_ready()
        if reason:
            return JSONResponse({"ready": False, "reason": reason}, status_code=503)
        return {"ready": True, "pose": "mavlink" if daemon.pose_source else "from requests"}

    @app.get("/v1/info")
    def info():
        return daemon.info()

    @app.get("/metrics", response_class=PlainTextResponse)
    def metrics():
        return PlainTextResponse(daemon.metrics_text(), media_type="text/plain; version=0.0.4")


def _frame_routes(app: FastAPI, daemon: Daemon) -> None:
    cfg = daemon.cfg

    @app.post("/v1/frame")
    async def frame(request: Request):
        images, fields = await form_parts(request, cfg)
        f, ms = await run_in_threadpool(daemon.encode, images, fields.get("pose"), time_of(fields))
        _ok(daemon, "/v1/frame")
        return {"uav_id": cfg.uav_id, "timestamp_us": f.time_us, "support_cells": int(f.state.support.sum()),
                "request_cells": int(f.state.request.sum()), "latency_ms": _rounded(ms)}

    @app.post("/predict")
    async def predict(request: Request):
        started = time.perf_counter()
        images, fields = await form_parts(request, cfg)
        fmt = fields.get("format", "json")
        if fmt not in FORMATS:
            raise ApiError(400, "bad format", f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        collaborate = fields.get("collaborate", "true").lower() not in ("0", "false", "no", "off")
        p = await run_in_threadpool(daemon.predict, images, fields.get("pose"), time_of(fields), collaborate,
                                    started)
        _ok(daemon, "/predict")
        summary = _summary(cfg.uav_id, p)
        body, media = prediction_body(fmt, summary, p.outputs["labels"], p.outputs["confidence"], p.absorbed.mask,
                                      p.frame.state.request, p.frame.state.support)
        headers = {} if fmt == "json" else {"X-MCOP-Summary": json.dumps(summary)}
        return Response(body, media_type=media, headers=headers)


def _summary(uav_id: int, p: Prediction) -> dict:
    return {"uav_id": uav_id, "timestamp_us": p.frame.time_us, "collaborate": p.collaborate, "peers": p.peers,
            "bytes_received": p.absorbed.bytes_used, "received_cells": int(p.absorbed.mask.sum()),
            "latency_ms": _rounded(p.latency_ms)}


def _collab_routes(app: FastAPI, daemon: Daemon) -> None:
    key = daemon.cfg.swarm_key

    @app.post("/v1/collab/request")
    async def collab_request(request: Request):
        if request.headers.get("content-type", "").split(";")[0] != REQUEST_TYPE:
            raise ApiError(415, "unsupported media type", f"send {REQUEST_TYPE}")
        body = await request.body()
        if len(body) > MAX_REQUEST_BYTES:
            raise ApiError(413, "request message too large", f"{len(body):,} bytes")
        if not verify(key, body, request.headers.get(HMAC_HEADER)):
            raise ApiError(401, "bad swarm key", f"missing or wrong {HMAC_HEADER}")
        blob = await run_in_threadpool(daemon.answer, body)
        _ok(daemon, "/v1/collab/request")
        if blob is None:
            return Response(status_code=204)
        return Response(blob, media_type=BLOB_TYPE, headers=sign(key, blob))


async def form_parts(request: Request, cfg: ServeConfig) -> tuple[list[bytes], dict[str, str]]:
    """The multipart upload: image files (each at most `max_upload_mb`) and short text fields."""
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
        form = await request.form(max_files=MAX_FILES, max_fields=MAX_FIELDS, max_part_size=MAX_FIELD_BYTES)
    except StarletteHTTPException as e:  # starlette's multipart parser refused the body
        raise ApiError(400, "bad multipart body", str(e.detail)) from None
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


def time_of(fields: dict) -> int:
    """`timestamp_us` of the form, or now."""
    text = fields.get("timestamp_us")
    if text is None:
        return int(time.time() * 1e6)
    if not (text.isascii() and text.isdigit()) or int(text) >= 2**63:
        raise ApiError(400, "bad timestamp_us", f"must be microseconds since the epoch, got {text[:40]!r}")
    return int(text)


def _ok(daemon: Daemon, path: str) -> None:
    daemon.metrics.inc("mcop_requests_total", endpoint=path, status=200)


def _rounded(ms: dict[str, float]) -> dict[str, float]:
    return {k: round(v, 1) for k, v in ms.items()}
