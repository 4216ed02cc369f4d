"""The daemon against an attacker or a broken peer (docs/SERVE.md, "Threat model"), as real
processes on loopback: hostile poses, timestamps, images and bodies; a peer that answers malformed
HTTP, redirects, trickles, or sends blobs with huge values, for another request or from another
UAV; replayed and stale requests. Every answer is a 4xx or 503, never a 5xx, and the daemon keeps
serving."""

from __future__ import annotations

import hashlib
import http.client
import json
import socketserver
import struct
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from mcop_edge.runtime import codec
from mcop_edge.runtime.manifest import ModelError, parse_manifest, read_manifest
from mcop_edge.service.demo import get, multipart, post_form, uav_frame
from mcop_edge.service.http_input import ApiError, authorize
from mcop_edge.service.peers import (
    HMAC_HEADER,
    NONCE_HEADER,
    REQUEST_TYPE,
    new_nonce,
    sign_answer,
    sign_request,
    verify_answer,
)

from .test_daemon import MODELS, free_port, start_daemon, stop

KEY, TOKEN = "swarm-s3cret", "api-t0ken"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class HostilePeer(socketserver.ThreadingTCPServer):
    """A peer on a raw socket, so that it can break HTTP; `mode` says how it answers."""

    daemon_threads = allow_reuse_address = True
    mode = "ok"

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _PeerHandler)
        self.url = f"http://127.0.0.1:{self.server_address[1]}"
        threading.Thread(target=self.serve_forever, daemon=True).start()


class _PeerHandler(socketserver.StreamRequestHandler):
    def handle(self):
        head = b""
        while not head.endswith(b"\r\n\r\n"):
            line = self.rfile.readline()
            if not line:
                return
            head += line
        headers = {k.strip().lower(): v.strip() for k, _, v in
                   (h.partition(":") for h in head.decode().split("\r\n")[1:] if h)}
        body = self.rfile.read(int(headers["content-length"]))
        self.wfile.write(_answer(self.server.mode, headers[NONCE_HEADER.lower()], body, self.wfile))


def _blob(request: bytes, sender: int = 2, dt_us: int = 0, scale: float | None = None) -> bytes:
    req = codec.decode_request(request)
    C, (Y, X) = 8, req.request.shape
    cells = req.request.copy()
    feats = np.ones((C, Y, X), np.float32)
    blob = codec.encode_blob(feats, cells, sender, req.ego, req.time_us + dt_us, "int8" if scale else "fp16")
    if scale:  # every value ±127 with a huge per-channel scale, CRC made right again
        body = bytearray(blob[:-4])
        body[32:32 + 4 * C] = struct.pack(f"<{C}f", *[scale] * C)
        blob = bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))
    return blob


def _ok(blob: bytes, nonce: str, request: bytes, ctype: str = "application/x-mcop-bev") -> bytes:
    sig = sign_answer(KEY, nonce, request, blob)[HMAC_HEADER]
    return (f"HTTP/1.1 200 OK\r\nContent-Type: {ctype}\r\n{HMAC_HEADER}: {sig}\r\nContent-Length: {len(blob)}\r\n"
            "Connection: close\r\n\r\n").encode() + blob


def _answer(mode: str, nonce: str, request: bytes, out) -> bytes:
    if mode == "ok":
        return _ok(_blob(request), nonce, request)
    if mode == "bad status line":
        return b"HTTP/1.1 abc\r\n\r\n"
    if mode == "line too long":
        return b"HTTP/1.1 200 OK\r\nX-Pad: " + b"a" * 70_000 + b"\r\n\r\n"
    if mode == "too many headers":
        return b"HTTP/1.1 200 OK\r\n" + b"".join(b"X-%d: 1\r\n" % i for i in range(120)) + b"\r\n"
    if mode == "broken chunked body":
        return b"HTTP/1.1 200 OK\r\nContent-Type: application/x-mcop-bev\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n"
    if mode == "redirect":
        return b"HTTP/1.1 302 Found\r\nLocation: http://169.254.169.254/latest/meta-data\r\nContent-Length: 0\r\n\r\n"
    if mode == "trickle":  # headers, then a byte every 100 ms for 5 s
        out.write(b"HTTP/1.1 200 OK\r\nContent-Type: application/x-mcop-bev\r\nContent-Length: 50\r\n\r\n")
        for _ in range(50):
            out.write(b"x")
            out.flush()
            time.sleep(0.1)
        return b""
    if mode == "huge int8 scales":
        return _ok(_blob(request, scale=3e38), nonce, request)
    if mode == "large int8 scales":
        return _ok(_blob(request, scale=1e36), nonce, request)
    if mode == "answer for another request":  # a validly signed answer, replayed for a new request
        old = codec.encode_request(1, 5, (0.0, 0.0, 55.0), 0.0, codec.decode_request(request).fingerprint,
                                   codec.decode_request(request).request)
        return _ok(_blob(request), "0" * 32, old)
    if mode == "from another UAV":
        return _ok(_blob(request, sender=3), nonce, request)
    if mode == "for another frame":
        return _ok(_blob(request, dt_us=-5_000_000), nonce, request)
    if mode == "not a blob":
        return _ok(_blob(request), nonce, request, ctype="text/html")
    raise ValueError(mode)


@pytest.fixture(scope="module")
def hostile(val_bench, tmp_path_factory):
    """One daemon (UAV 1) with a swarm key and an API token, whose one peer (UAV 2) is hostile."""
    tmp = tmp_path_factory.mktemp("hostile")
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    peer = HostilePeer()
    port = free_port()
    p = start_daemon(tmp, 1, port, u.cameras, [f"2={peer.url}"], key=KEY, api_token=TOKEN)
    yield {"url": f"http://127.0.0.1:{port}", "u": u, "peer": peer, "proc": p}
    stop(p)
    peer.shutdown()


def _predict(h, fields=None, files=None, collaborate=False, timeout=30.0, headers=AUTH):
    u = h["u"]
    fields = {"pose": u.pose_json, "collaborate": str(collaborate).lower(), **(fields or {})}
    return post_form(h["url"] + "/predict", fields, files if files is not None else [("images", u.images[0])],
                     timeout=timeout, headers=headers)


def _refused(status: int, body: bytes, code: int, error: str | None = None) -> None:
    assert status == code, (status, body[:300])
    answer = json.loads(body)
    assert error is None or answer["error"] == error, answer


def _alive(h) -> None:
    assert h["proc"].poll() is None
    status, body = get(h["url"] + "/healthz")
    assert status == 200, body


def _rss_mib(h) -> float:
    text = get(h["url"] + "/metrics")[1].decode()
    return float(next(line.split()[1] for line in text.splitlines()
                      if line.startswith("process_resident_memory_bytes"))) / 2**20


HOSTILE_POSES = {
    "attitude as a list": '{"position": [0, 0, 55], "attitude": [0, 0, 0]}',
    "attitude as a string": '{"position": [0, 0, 55], "attitude": "level"}',
    "attitude as a number": '{"position": [0, 0, 55], "attitude": 3}',
    "attitude null": '{"position": [0, 0, 55], "attitude": null}',
    "deep nesting": "[" * 3000,
    "400-digit integer": '{"position": [0, 0, ' + "9" * 400 + '], "attitude": {"yaw": 0}}',
    "altitude 1e308": '{"position": [0, 0, 1e308], "attitude": {"yaw": 0}}',
    "boolean as a number": '{"position": [true, 0, 55], "attitude": {"yaw": 0}}',
    "string as a number": '{"position": ["0", 0, 55], "attitude": {"yaw": 0}}',
    "NaN": '{"position": [0, 0, 55], "attitude": {"yaw": NaN}}',
    "lat out of range": '{"lat": 123, "lon": 8, "alt": 500, "attitude": {"yaw": 0}}',
}


@pytest.mark.parametrize("name", list(HOSTILE_POSES))
def test_hostile_poses_are_400(hostile, name):
    status, _, body = _predict(hostile, {"pose": HOSTILE_POSES[name]})
    _refused(status, body, 400, "bad pose")
    _alive(hostile)


@pytest.mark.parametrize("text", ["²", "①", "9" * 5000, "-5", "1e6", str(int((time.time() + 3600) * 1e6)),
                                  "9223372036854775807"])
def test_hostile_timestamps_are_400(hostile, text):
    status, _, body = _predict(hostile, {"timestamp_us": text})
    _refused(status, body, 400, "bad timestamp_us")


def test_a_frame_far_in_the_future_cannot_pin_the_latest_frame(hostile):
    u = hostile["u"]
    status, _, body = post_form(hostile["url"] + "/v1/frame", {"pose": u.pose_json,
                                                               "timestamp_us": "9223372036854775807"},
                                [("images", u.images[0])], headers=AUTH)
    _refused(status, body, 400, "bad timestamp_us")
    latest = json.loads(get(hostile["url"] + "/v1/info")[1])["latest_frame_us"]
    assert latest is None or abs(latest / 1e6 - time.time()) < 60


def _png(w: int, h: int) -> bytes:
    return cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()


@pytest.mark.parametrize("w, h", [(1, 1_000_000), (1, 4000), (4000, 1), (100_000, 100)])
def test_images_of_a_wrong_shape_are_refused_before_they_cost_memory(hostile, w, h):
    before = _rss_mib(hostile)
    t0 = time.perf_counter()
    status, _, body = _predict(hostile, files=[("images", _png(w, h))])
    _refused(status, body, 400, "bad image")
    assert "aspect ratio" in json.loads(body)["detail"]
    assert time.perf_counter() - t0 < 2.0 and _rss_mib(hostile) - before < 50


def test_bodies_are_bounded_as_they_arrive(hostile):
    url = hostile["url"].replace("http://", "")
    before = _rss_mib(hostile)
    # a peer request of 4 MiB, declared: drained and refused, never held
    conn = http.client.HTTPConnection(url, timeout=30)
    conn.request("POST", "/v1/collab/request", body=b"\0" * (4 << 20),
                 headers={"Content-Type": REQUEST_TYPE, NONCE_HEADER: new_nonce()})
    r = conn.getresponse()
    _refused(r.status, r.read(), 413, "request message too large")
    # the same, chunked (no Content-Length to check)
    conn = http.client.HTTPConnection(url, timeout=30)
    conn.request("POST", "/v1/collab/request", body=iter([b"\0" * (1 << 20)] * 4), encode_chunked=True,
                 headers={"Content-Type": REQUEST_TYPE, NONCE_HEADER: new_nonce()})
    r = conn.getresponse()
    _refused(r.status, r.read(), 413, "request message too large")
    # an upload of 30 text fields of 1 MB each, chunked: refused at the first field's 64 KiB
    body, ctype = multipart({f"f{i}": "x" * 1_000_000 for i in range(30)}, [("images", hostile["u"].images[0])])
    conn = http.client.HTTPConnection(url, timeout=30)
    conn.request("POST", "/predict", body=iter([body[i:i + 65536] for i in range(0, len(body), 65536)]),
                 encode_chunked=True, headers={"Content-Type": ctype, **AUTH})
    r = conn.getresponse()
    _refused(r.status, r.read(), 400, "bad multipart body")
    # an upload declaring 1 GB: refused before a byte of it is read
    conn = http.client.HTTPConnection(url, timeout=30)
    conn.putrequest("POST", "/predict")
    for k, v in {"Content-Type": ctype, "Content-Length": str(10**9), **AUTH}.items():
        conn.putheader(k, v)
    conn.endheaders()
    r = conn.getresponse()
    _refused(r.status, r.read(), 413, "upload too large")
    assert _rss_mib(hostile) - before < 50
    _alive(hostile)


def test_the_frame_api_needs_the_token_or_loopback(hostile):
    status, _, body = _predict(hostile, headers={})
    _refused(status, body, 401, "bad api token")
    status, _, body = _predict(hostile, headers={"Authorization": "Bearer wrong"})
    _refused(status, body, 401, "bad api token")

    class Remote:  # what a request from another host looks like to the check, without a token configured
        client = type("Client", (), {"host": "10.1.2.3"})()
        headers: dict = {}

    class Local(Remote):
        client = type("Client", (), {"host": "127.0.0.1"})()

    open_cfg = type("Cfg", (), {"api_token": None})()
    with pytest.raises(ApiError) as e:
        authorize(Remote(), open_cfg)
    assert e.value.status == 403
    authorize(Local(), open_cfg)


@pytest.mark.parametrize("mode, status", [
    ("ok", "ok"),
    ("bad status line", "error"), ("line too long", "error"), ("too many headers", "error"),
    ("broken chunked body", "error"), ("redirect", "error"), ("trickle", "timeout"),
    ("huge int8 scales", "error"), ("large int8 scales", "error"), ("answer for another request", "error"),
    ("from another UAV", "error"), ("for another frame", "error"), ("not a blob", "error"),
])
def test_a_hostile_peer_is_that_peers_error(hostile, mode, status):
    hostile["peer"].mode = mode
    t0 = time.perf_counter()
    code, _, body = _predict(hostile, collaborate=True)
    wall = time.perf_counter() - t0
    assert code == 200, body[:300]
    answer = json.loads(body)
    peer = answer["peers"][0]
    assert peer["status"] == status, peer
    if status == "ok":
        assert answer["received_cells"] > 0
    else:
        assert answer["received_cells"] == 0 and answer["bytes_received"] == 0
    assert wall < 2.0 and answer["latency_ms"]["peers"] < 400  # one deadline (150 ms), whatever the peer does
    detail = peer.get("detail", "")
    expected = {"redirect": "redirects are not followed", "huge int8 scales": "int8 scales",
                "large int8 scales": "int8 scales", "answer for another request": "HMAC",
                "from another UAV": "from UAV 3", "for another frame": "-5000 ms", "not a blob": "text/html"}
    assert expected.get(mode, "") in detail, detail
    _alive(hostile)


def test_replayed_and_stale_requests_are_refused(hostile):
    url = hostile["url"].replace("http://", "")
    fingerprint = json.loads(get(hostile["url"] + "/v1/info")[1])["model"]["fingerprint"]

    def ask(body: bytes, nonce: str) -> tuple[int, bytes]:
        conn = http.client.HTTPConnection(url, timeout=10)
        conn.request("POST", "/v1/collab/request", body=body, headers={
            "Content-Type": REQUEST_TYPE, NONCE_HEADER: nonce, **sign_request(KEY, nonce, body)})
        r = conn.getresponse()
        return r.status, r.read()

    now = int(time.time() * 1e6)
    fresh = codec.encode_request(2, now, (0.0, 0.0, 55.0), 0.0, fingerprint, np.ones((32, 32), bool))
    nonce = new_nonce()
    assert ask(fresh, nonce)[0] in (200, 204)
    status, body = ask(fresh, nonce)  # the same signed request again
    _refused(status, body, 409, "replayed request")
    old = codec.encode_request(2, now - 30_000_000, (0.0, 0.0, 55.0), 0.0, fingerprint, np.ones((32, 32), bool))
    status, body = ask(old, new_nonce())  # signed, new nonce, but for a time 30 s ago
    _refused(status, body, 409, "stale request")
    status, body = ask(fresh, "nonce")
    _refused(status, body, 400, "bad nonce")


def test_manifest_graph_files_stay_inside_the_model_folder():
    raw = read_manifest(MODELS).raw
    for bad in ("../encoder.onnx", "/etc/passwd", "sub/encoder.onnx", "..", "~root"):
        evil = json.loads(json.dumps(raw))
        evil["graphs"]["encoder"]["file"] = bad
        with pytest.raises(ModelError, match="plain file name"):
            parse_manifest(evil)


def test_the_daemon_is_still_up_and_right_after_all_of_it(hostile):
    hostile["peer"].mode = "ok"
    status, _, body = _predict(hostile, collaborate=True)
    assert status == 200 and json.loads(body)["peers"][0]["status"] == "ok"
    text = get(hostile["url"] + "/metrics")[1].decode()
    assert 'status="500"' not in text
    assert not any(line.startswith("mcop_requests_total{") and 'endpoint="/' not in line and "other" not in line
                   for line in text.splitlines())


def test_the_signed_answer_is_bound_to_its_request():
    nonce, other = new_nonce(), new_nonce()
    request, blob = b"MREQ request", b"MBEV blob"
    sig = sign_answer(KEY, nonce, request, blob)[HMAC_HEADER]
    assert verify_answer(KEY, nonce, request, blob, sig)
    assert not verify_answer(KEY, other, request, blob, sig)
    assert not verify_answer(KEY, nonce, request + b"x", blob, sig)
    assert sig != hashlib.sha256(blob).hexdigest()
