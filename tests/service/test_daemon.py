"""`mcop-edge serve` as real processes on loopback: two daemons exchanging blobs (the fused result
equal to the same graphs, selection and codec in-process), a dead or silent peer, bad inputs, the
swarm key, and the MAVLink-fed readiness."""

import http.server
import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import zlib
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.reader import SynthDataset
from mcop_edge.models.data.source import ModelInput
from mcop_edge.runtime import codec
from mcop_edge.runtime.engine import Engine, EngineOptions
from mcop_edge.runtime.node import Node, NodeConfig
from mcop_edge.runtime.pipeline import predict_swarm
from mcop_edge.runtime.pose import Camera, rig_ego_to_pixel
from mcop_edge.service.config import CameraConfig
from mcop_edge.service.demo import ORIGIN, daemon_toml, get, post_form, uav_frame
from mcop_edge.service.peers import HMAC_HEADER, NONCE_HEADER, REQUEST_TYPE, new_nonce, sign_request
from mcop_edge.service.pose_field import parse_pose

REPO = Path(__file__).resolve().parents[2]
MODELS = str(REPO / "models" / "zoo" / "tiny")
CLI = [sys.executable, "-m", "mcop_edge.service.cli"]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_ports(n: int, kind=socket.SOCK_STREAM) -> int:
    """A first port with the next n − 1 free too: `mcop-edge demo` numbers its daemons' HTTP ports and its
    autopilots' MAVLink ports from the one it is given (one free port alone let a daemon find the next taken)."""
    for _ in range(50):
        base = free_port(kind)
        try:
            for p in range(base, base + n):
                with socket.socket(socket.AF_INET, kind) as s:
                    s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
    raise AssertionError(f"no run of {n} free ports")


def start_daemon(tmp: Path, uav_id: int, port: int, cameras, peers=(), mavlink=None, key=None,
                 **settings) -> subprocess.Popen:
    cfg = tmp / f"uav{uav_id}-{port}.toml"
    cfg.write_text(daemon_toml(uav_id, port, MODELS, list(peers), mavlink, cameras, swarm_key=key, **settings))
    log = (tmp / f"uav{uav_id}-{port}.log").open("w")
    p = subprocess.Popen(CLI + ["serve", "--config", str(cfg)], stdout=log, stderr=subprocess.STDOUT,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 60
    while get(f"http://127.0.0.1:{port}/healthz")[0] != 200:
        assert p.poll() is None, (tmp / f"uav{uav_id}-{port}.log").read_text()
        assert time.time() < deadline, "daemon did not start"
        time.sleep(0.1)
    return p


def stop(p: subprocess.Popen) -> None:
    p.terminate()
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()


@pytest.fixture(scope="module")
def swarm(val_bench, tmp_path_factory):
    bench = Path(val_bench["out"])
    tmp = tmp_path_factory.mktemp("daemons")
    ufs = [uav_frame(bench, "scene_0008", 0, k) for k in range(2)]
    ports = [free_port(), free_port()]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    procs = [start_daemon(tmp, k + 1, ports[k], ufs[k].cameras, [urls[1 - k]]) for k in range(2)]
    yield {"urls": urls, "ufs": ufs, "procs": procs, "tmp": tmp, "bench": str(bench)}
    for p in procs:
        stop(p)


def frame_fields(u, t_us: int, **extra) -> dict:
    return {"timestamp_us": str(t_us), "pose": u.pose_json, **extra}


def test_two_daemons_fuse_exactly_what_the_graphs_compute_in_process(swarm):
    urls, ufs = swarm["urls"], swarm["ufs"]
    t = int(time.time() * 1e6)
    for url, u in zip(urls, ufs):
        status, _, body = post_form(url + "/v1/frame", frame_fields(u, t), [("images", p) for p in u.images])
        assert status == 200, body
    status, headers, body = post_form(urls[0] + "/predict", frame_fields(u := ufs[0], t, format="npz"),
                                      [("images", p) for p in u.images])
    assert status == 200, body
    summary = json.loads({k.lower(): v for k, v in headers.items()}["x-mcop-summary"])
    assert [p["status"] for p in summary["peers"]] == ["ok"] and summary["bytes_received"] > 36
    with np.load(io.BytesIO(body)) as z:
        served, served_mask = z["labels"], z["received_mask"]

    # the expectation comes from the benchmark's own arrays, not from the daemon's pose parsing,
    # fitted to the model's image size as the daemon fits an upload
    engine = Engine(MODELS, EngineOptions(intra_op_threads=1))
    ds = SynthDataset(swarm["bench"], split="val")
    frame = ModelInput(engine.manifest.image_size, ds.grid).fit(ds[0])  # scene_0008, frame 0
    nodes = [Node(engine, NodeConfig(uav_id=k + 1)) for k in range(2)]  # the daemons' protocol, in process
    frames = [node.encode(frame.images[k], frame.ego_to_pixel[k].astype(np.float32), frame.world_from_ego[k],
                          float(frame.altitude[k]), t) for k, node in enumerate(nodes)]
    ego, peer = nodes
    blob = peer.answer(frames[1], ego.ask(frames[0]))
    absorbed = ego.absorb([blob])
    expected = ego.fuse(frames[0], absorbed)["labels"]
    assert absorbed.reports[0].error == "" and absorbed.reports[0].sender == 2
    assert np.array_equal(served_mask, absorbed.mask)
    assert np.array_equal(served, expected)
    assert summary["peers"][0]["bytes"] == len(blob) == summary["bytes_received"]
    swarm_labels = predict_swarm(engine, frame.images[:2], frame.ego_to_pixel[:2].astype(np.float32),
                                 frame.world_from_ego[:2], frame.altitude[:2])[0]["labels"]
    assert np.array_equal(served, swarm_labels)


def test_the_daemon_poses_and_projects_a_frame_as_the_benchmark_defines_it(swarm):
    """The pose field (position, roll, pitch, yaw) and the camera table give the benchmark's own
    world_from_ego and ego_to_pixel: a flipped yaw or a dropped roll in parse_pose fails here."""
    frame = SynthDataset(swarm["bench"], split="val")[0]
    assert max(abs(u.roll) for u in swarm["ufs"]) > 5e-3  # the frame exercises the roll
    for k, u in enumerate(swarm["ufs"]):
        pose = parse_pose(u.pose_json, ORIGIN, 0)
        assert np.allclose(pose.world_from_ego(), frame.world_from_ego[k], atol=1e-9)
        cams = [CameraConfig(**{**c, "K": tuple(map(tuple, c["K"]))}) for c in u.cameras]
        e2p = rig_ego_to_pixel(pose, [Camera(c.intrinsics(), c.camera().body_from_camera) for c in cams])
        assert np.allclose(e2p, frame.ego_to_pixel[k], rtol=1e-5, atol=1e-3)  # the daemon projects in float32


def test_bad_inputs_get_4xx_json_and_the_daemon_keeps_serving(swarm, tmp_path):
    url, u = swarm["urls"][0], swarm["ufs"][0]
    t = int(time.time() * 1e6)
    cases = [
        (frame_fields(u, t), [("images", b"definitely not an image")], 400, "bad image"),
        (frame_fields(u, t), [("images", u.images[0]), ("images", u.images[0])], 400, "wrong camera count"),
        (frame_fields(u, t), [("images", b"\xff\xd8\xff" + b"\0" * (50 * 1024 * 1024))], 413, ""),
        ({"timestamp_us": "soon", "pose": u.pose_json}, [("images", u.images[0])], 400, "bad timestamp_us"),
        ({"pose": '{"position": [0, 0]}'}, [("images", u.images[0])], 400, "bad pose"),
        ({"pose": u.pose_json, "format": "xml"}, [("images", u.images[0])], 400, "bad format"),
        ({}, [("images", u.images[0])], 503, "no pose"),
        ({"pose": u.pose_json}, [], 400, "no images"),
    ]
    for fields, files, code, error in cases:
        status, _, body = post_form(url + "/predict", fields, files)
        assert status == code, (error, status, body[:200])
        assert "error" in json.loads(body) and error in json.loads(body)["error"]
    fingerprint = json.loads(get(url + "/v1/info")[1])["model"]["fingerprint"]
    good = codec.encode_request(9, t, (0.0, 0.0, 50.0), 0.0, fingerprint, np.ones((32, 32), bool))
    absurd = bytearray(good[:-4])
    absurd[64:68] = (65535).to_bytes(2, "little") * 2
    absurd = bytes(absurd) + zlib.crc32(bytes(absurd)).to_bytes(4, "little")
    collab = [(good[:100], 400, "bad request message"),  # truncated
              (good[:-1] + bytes([good[-1] ^ 1]), 400, "bad request message"),  # wrong CRC
              (absurd, 400, "bad request message"),  # absurd grid in the header
              (codec.encode_request(9, t, (0.0, 0.0, 50.0), 0.0, "00" * 32, np.ones((32, 32), bool)), 409,
               "wrong fingerprint")]
    for body, code, error in collab:
        req = urllib.request.Request(url + "/v1/collab/request", data=body,
                                     headers={"Content-Type": REQUEST_TYPE, NONCE_HEADER: new_nonce()})
        try:
            urllib.request.urlopen(req, timeout=10)
            raise AssertionError("accepted")
        except urllib.error.HTTPError as e:
            assert e.code == code and json.loads(e.read())["error"] == error
    req = urllib.request.Request(url + "/v1/collab/request", data=good, headers={"Content-Type": "text/plain"})
    with pytest.raises(urllib.error.HTTPError, match="415"):
        urllib.request.urlopen(req, timeout=10)
    assert get(url + "/healthz")[0] == 200 and swarm["procs"][0].poll() is None
    metrics = get(url + "/metrics")[1].decode()
    assert 'mcop_requests_total{endpoint="/predict",status="400"}' in metrics


def test_a_peer_killed_mid_run(swarm):
    stop(swarm["procs"][1])
    u = swarm["ufs"][0]
    status, _, body = post_form(swarm["urls"][0] + "/predict", frame_fields(u, int(time.time() * 1e6)),
                                [("images", p) for p in u.images])
    assert status == 200 and json.loads(body)["peers"][0]["status"] == "error"


class _Peer(http.server.BaseHTTPRequestHandler):
    """A misbehaving peer: answers every request with a damaged blob, or never answers."""

    mode = "garbage"

    def do_POST(self):
        self.rfile.read(int(self.headers["Content-Length"]))
        if self.mode == "silent":
            time.sleep(3.0)
        self.send_response(200)
        self.send_header("Content-Type", "application/x-mcop-bev")
        self.end_headers()
        self.wfile.write(b"MBEV" + b"\x01" * 60)

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("mode", ["garbage", "silent", "dead"])
def test_a_bad_silent_or_dead_peer_does_not_stop_the_ego(val_bench, tmp_path, mode):
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    peer_port = free_port()
    server = None
    if mode != "dead":
        handler = type("Peer", (_Peer,), {"mode": mode})
        server = http.server.ThreadingHTTPServer(("127.0.0.1", peer_port), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
    port = free_port()
    p = start_daemon(tmp_path, 1, port, u.cameras, [f"http://127.0.0.1:{peer_port}"])
    try:
        t0 = time.perf_counter()
        status, _, body = post_form(f"http://127.0.0.1:{port}/predict", frame_fields(u, int(time.time() * 1e6)),
                                    [("images", u.images[0])])
        wall = time.perf_counter() - t0
        assert status == 200, body
        answer = json.loads(body)
        peers = answer["peers"]
        assert peers[0]["status"] == {"garbage": "error", "silent": "timeout", "dead": "error"}[mode], peers
        if mode == "silent":  # waited for the 150 ms deadline, not for the peer's 3 s
            assert 150.0 <= peers[0]["ms"] < 600.0 and answer["latency_ms"]["peers"] < 600.0
            assert wall < 2.9
    finally:
        stop(p)
        if server:
            server.shutdown()


def test_swarm_key_is_required_for_collaboration(val_bench, tmp_path):
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    port = free_port()
    p = start_daemon(tmp_path, 1, port, u.cameras, key="s3cret")
    url = f"http://127.0.0.1:{port}"
    try:
        fingerprint = json.loads(get(url + "/v1/info")[1])["model"]["fingerprint"]
        body = codec.encode_request(2, int(time.time() * 1e6), (0.0, 0.0, 50.0), 0.0, fingerprint,
                                    np.ones((32, 32), bool))
        n1, n2 = new_nonce(), new_nonce()
        for nonce, headers, code, error in ((n1, {}, 401, "bad swarm key"),
                                            (n1, sign_request("wrong", n1, body), 401, "bad swarm key"),
                                            (n1, sign_request("s3cret", n2, body), 401, "bad swarm key"),  # other nonce
                                            (n1, sign_request("s3cret", n1, body), 204, ""),
                                            (n1, sign_request("s3cret", n1, body), 409, "replayed request")):
            req = urllib.request.Request(url + "/v1/collab/request", data=body,
                                         headers={"Content-Type": REQUEST_TYPE, NONCE_HEADER: nonce, **headers})
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    assert r.status == code
            except urllib.error.HTTPError as e:
                assert e.code == code and json.loads(e.read())["error"] == error
        assert HMAC_HEADER == "X-MCOP-HMAC"
    finally:
        stop(p)


def test_readiness_follows_the_mavlink_pose(val_bench, tmp_path):
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    port, mav = free_port(), free_port(socket.SOCK_DGRAM)
    url = f"http://127.0.0.1:{port}"
    p = start_daemon(tmp_path, 1, port, u.cameras, mavlink=f"udpin:127.0.0.1:{mav}")
    sim = None
    try:
        status, body = get(url + "/readyz")
        assert status == 503 and "link lost" in json.loads(body)["reason"]  # no HEARTBEAT yet
        x, y, z = u.position
        sim = subprocess.Popen(CLI + ["sim-autopilot", "--connect", f"udpout:127.0.0.1:{mav}", "--trajectory", "hover",
                                      f"--center={x},{y}", f"--altitude={z}", f"--yaw={np.degrees(u.yaw)}"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 20
        while get(url + "/readyz")[0] != 200:
            assert time.time() < deadline, get(url + "/readyz")
            time.sleep(0.1)
        status, _, body = post_form(url + "/predict", {}, [("images", u.images[0])])  # pose from MAVLink
        assert status == 200, body
        info = json.loads(get(url + "/v1/info")[1])
        assert info["pose_source"]["link"] and info["pose_source"]["messages"]["ATTITUDE"] > 0
        stop(sim)
        deadline = time.time() + 10
        while get(url + "/readyz")[0] != 503:
            assert time.time() < deadline
            time.sleep(0.1)
        status, _, body = post_form(url + "/predict", {}, [("images", u.images[0])])
        assert status == 503 and json.loads(body)["error"] == "no pose"
        status, _, body = post_form(url + "/predict", {"pose": u.pose_json}, [("images", u.images[0])])
        assert status == 200  # a pose in the request always works
    finally:
        if sim:
            sim.kill()
        stop(p)


def test_demo_command_runs_a_swarm_and_cleans_up(val_bench, tmp_path):
    out = tmp_path / "demo"
    port, mav = free_ports(2), free_ports(2, socket.SOCK_DGRAM)
    r = subprocess.run(CLI + ["demo", "--data", val_bench["out"], "--models", MODELS, "--out", str(out), "--uavs", "2",
                              "--frames", "1", "--port", str(port), "--mavlink-port", str(mav), "--json",
                              str(tmp_path / "demo.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads((tmp_path / "demo.json").read_text())
    assert result["uavs"] == 2 and result["bytes_per_transmission"]["count"] == 2
    assert 0 < result["miou_alone_in_mask_swarm"] < result["miou_collaborative_in_mask_swarm"] <= 100  # peers help
    assert "with peers, inside mask_swarm" in r.stdout and "stopped 4 processes" in r.stdout
    assert (out / "demo.png").stat().st_size > 10_000
    assert get(f"http://127.0.0.1:{port}/healthz")[0] == 0  # the daemons are gone
    bad = subprocess.run(CLI + ["demo", "--data", str(tmp_path / "nowhere")], capture_output=True, text=True)
    assert bad.returncode == 2 and "not a benchmark" in bad.stderr


def test_serve_refuses_a_bad_model_folder_or_config_before_starting(tmp_path):
    r = subprocess.run(CLI + ["serve", "--models", str(tmp_path), "--port", str(free_port())], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "manifest.json not found" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "bad.toml").write_text("port = 'eighty'\n")
    r = subprocess.run(CLI + ["serve", "--config", str(tmp_path / "bad.toml")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
