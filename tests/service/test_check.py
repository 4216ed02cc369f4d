"""`mcop-edge check` against real daemons, a real simulated autopilot over UDP and real peers: a
healthy UAV passes, and each failure it claims to catch fails it (exit 1): a peer with another
model, another swarm key or another id, an unreachable peer, no MAVLink, a stale pose, a link too
slow for the budget."""

import json
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.runtime import codec
from mcop_edge.runtime.blob_size import blob_bytes
from mcop_edge.runtime.manifest import read_manifest
from mcop_edge.service.check import HTTP_OVERHEAD_BYTES, check_budget
from mcop_edge.service.config import ConfigError, ServeConfig, load_config
from mcop_edge.service.demo import daemon_toml, get, post_form, uav_frame
from mcop_edge.service.peers import PeerClient

from .test_daemon import CLI, MODELS, free_port, start_daemon, stop
from .test_mavlink import ORIGIN, free_udp_port, start_sim

KEY = "check-test-swarm-key"


def run_check(*args: str, timeout: float = 60) -> tuple[int, dict, str]:
    """Exit code, results by name, and what it printed."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "check.json"
        out = subprocess.run(CLI + ["check", *args, "--json", str(report)], capture_output=True, text=True,
                             timeout=timeout)
        results = json.loads(report.read_text())["results"] if report.exists() else []
    return out.returncode, {r["name"]: r for r in results}, out.stdout + out.stderr


def other_model(tmp: Path) -> str:
    """The bundled model folder with another fingerprint in its manifest (a peer that was updated)."""
    folder = tmp / "other-model"
    shutil.copytree(MODELS, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["model_fingerprint"] = "0" * 64
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return str(folder)


def wait_until_bound(port: int, timeout: float = 30.0) -> None:
    """Until a process has bound UDP `port` (the check's udpin socket)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing bound UDP {port}")


@pytest.fixture(scope="module")
def swarm(tmp_path_factory):
    """UAV 1 fed by a simulated autopilot, its peer UAV 2, and three peers that must fail: UAV 3 on
    another model, UAV 4 with another swarm key."""
    tmp = tmp_path_factory.mktemp("check")
    ports = {k: free_port() for k in (1, 2, 3, 4)}
    url = {k: f"http://127.0.0.1:{p}" for k, p in ports.items()}
    mav = free_udp_port()
    procs = []
    try:
        procs.append(start_daemon(tmp, 1, ports[1], [], [f"2={url[2]}"], f"udpin:127.0.0.1:{mav}", key=KEY,
                                  byte_budget=2048, link_bytes_per_s=20000.0, frame_rate_hz=2.0))
        procs.append(start_sim(mav, "--rate", "4"))  # the daemon asks for 20 Hz
        procs.append(start_daemon(tmp, 2, ports[2], [], [url[1]], key=KEY))
        other = tmp / "uav3.toml"
        other.write_text(daemon_toml(3, ports[3], other_model(tmp), [], None, [], swarm_key=KEY))
        procs.append(subprocess.Popen(CLI + ["serve", "--config", str(other)], stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL))
        procs.append(start_daemon(tmp, 4, ports[4], [], [], key="another-key"))
        deadline = time.time() + 60
        while get(url[3] + "/healthz")[0] != 200:
            assert time.time() < deadline, "UAV 3 did not start"
            time.sleep(0.1)
        config = next(tmp.glob(f"uav1-{ports[1]}.toml"))
        yield {"config": str(config), "url": url, "tmp": tmp}
    finally:
        for p in procs:
            stop(p)


def test_a_healthy_uav_passes_and_mavlink_is_read_through_its_daemon(swarm):
    time.sleep(2.5)  # two seconds of the requested rate
    rc, r, text = run_check("--config", swarm["config"])
    assert rc == 0, text
    assert [n for n in r] == ["model", "provider", "daemon", "mavlink", "pose", "peer 2", "budget"], text
    assert all(v["status"] == "ok" for v in r.values()), text
    assert "through the daemon" in r["mavlink"]["detail"]
    assert 15 < r["mavlink"]["rates_hz"]["attitude"] < 25, "the daemon's SET_MESSAGE_INTERVAL (20 Hz) took"
    assert r["pose"]["age_s"] < 0.5 and r["pose"]["position_source"] == "GLOBAL_POSITION_INT"
    peer = r["peer 2"]
    assert "key accepted" in peer["detail"] and abs(peer["offset_ms"]) < 50  # the same clock, on loopback
    assert peer["fingerprint"] == r["model"]["fingerprint"]
    # (2,048 + 204 + HTTP) B × 1 peer × 2 Hz
    assert r["budget"]["bytes_per_s"] == pytest.approx(2 * (2048 + 204 + HTTP_OVERHEAD_BYTES))


def test_each_bad_peer_fails_the_check(swarm):
    url, dead = swarm["url"], f"http://127.0.0.1:{free_port()}"
    rc, r, text = run_check("--config", swarm["config"], "--peer", url[3], "--peer", url[4], "--peer",
                            f"5={url[2]}", "--peer", dead, "--peer", url[1])
    assert rc == 1, text
    assert r["peer 3"]["status"] == "fail" and "another model" in r["peer 3"]["detail"], text
    assert r["peer 4"]["status"] == "fail" and "401" in r["peer 4"]["detail"], text  # another swarm key
    assert r["peer 2"]["status"] == "fail" and "configured as UAV 5" in r["peer 2"]["detail"], text
    assert r["peer"]["status"] == "fail" and "not reachable" in r["peer"]["detail"], text
    assert r["peer 1"]["status"] == "fail" and "own id" in r["peer 1"]["detail"], text


def test_no_mavlink_fails_without_a_daemon():
    rc, r, text = run_check("--models", MODELS, "--port", str(free_port()), "--mavlink",
                            f"udpin:127.0.0.1:{free_udp_port()}", "--listen", "1")
    assert rc == 1, text
    assert r["daemon"]["status"] == "skip" and r["mavlink"]["status"] == "fail"
    assert "no HEARTBEAT" in r["mavlink"]["detail"], text


def test_a_stale_pose_fails_with_the_link_up(tmp_path):
    port, report = free_udp_port(), tmp_path / "check.json"
    check = subprocess.Popen(CLI + ["check", "--models", MODELS, "--port", str(free_port()), "--mavlink",
                                    f"udpin:127.0.0.1:{port}", "--origin", ",".join(map(str, ORIGIN)),
                                    "--listen", "3.5", "--json", str(report)], stdout=subprocess.PIPE, text=True)
    sim = None
    try:
        wait_until_bound(port)
        sim = start_sim(port, "--pose-for", "1.0")
        text = check.communicate(timeout=60)[0]
    finally:
        check.kill()
        if sim is not None:
            stop(sim)
    r = {x["name"]: x for x in json.loads(report.read_text())["results"]}
    assert check.returncode == 1, text
    assert r["mavlink"]["status"] == "ok", text  # HEARTBEAT goes on
    assert r["pose"]["status"] == "fail" and "stale" in r["pose"]["detail"], text
    # the age it reports is past the limit it names; how far past depends on when the simulator started
    assert r["pose"]["age_s"] > ServeConfig().pose_stale_s


def test_the_budget_is_held_to_the_link_rate():
    m = read_manifest(MODELS)
    cells = int(np.prod(m.bev.shape))
    request = len(codec.encode_request(1, 0, (0.0, 0.0, 0.0), 0.0, m.fingerprint, np.zeros(m.bev.shape, bool)))
    assert request == 204  # 76-byte header + 1,024-bit bitmap + CRC (docs/PROTOCOL.md)
    peers = ("http://a:1", "http://b:1", "http://c:1")
    fits = check_budget(ServeConfig(peers=peers, byte_budget=1024, frame_rate_hz=2.0, link_bytes_per_s=12000.0), m)
    assert fits.status == "ok" and fits.data["bytes_per_s"] == 3 * 2 * (1024 + 204 + HTTP_OVERHEAD_BYTES)
    slow = check_budget(ServeConfig(peers=peers, byte_budget=2048, frame_rate_hz=2.0, link_bytes_per_s=12000.0), m)
    assert slow.status == "fail" and "a byte_budget of 1,284 B would fit" in slow.detail  # 12000/6 − 204 − 512
    whole = check_budget(ServeConfig(peers=peers, frame_rate_hz=1.0), m)
    assert whole.status == "skip" and whole.data["blob_bytes"] == blob_bytes(cells, 8, cells) == 16548
    with pytest.raises(ConfigError, match="link_bytes_per_s must be positive"):
        load_config(None, env={}, link_bytes_per_s=-1.0)
    with pytest.raises(ConfigError, match="frame_rate_hz must be positive"):
        load_config(None, env={}, frame_rate_hz=0.0)


class CountingProxy:
    """A TCP proxy in front of a daemon that counts the bytes each way."""

    def __init__(self, target_port: int) -> None:
        self.target, self.up, self.down = target_port, 0, 0
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target))
            threading.Thread(target=self._pipe, args=(client, upstream, "up"), daemon=True).start()
            threading.Thread(target=self._pipe, args=(upstream, client, "down"), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket, way: str) -> None:
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            if not data:
                for s in (src, dst):
                    try:
                        s.shutdown(socket.SHUT_RDWR)
                    except OSError:
                        pass
                return
            setattr(self, way, getattr(self, way) + len(data))
            dst.sendall(data)


def test_the_http_overhead_is_the_measured_one(swarm, val_bench):
    """The budget's HTTP figure against the bytes of a real signed exchange: UAV 2 holds a frame,
    and a request for every cell goes to it through a proxy that counts what crosses."""
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 1)
    t_us = int(time.time() * 1e6)
    status, _, body = post_form(swarm["url"][2] + "/v1/frame", {"timestamp_us": str(t_us), "pose": u.pose_json},
                                [("images", p) for p in u.images])
    assert status == 200, body
    m = read_manifest(MODELS)
    request = codec.encode_request(1, t_us, (0.0, 0.0, 55.0), 0.0, m.fingerprint, np.ones(m.bev.shape, bool))
    proxy = CountingProxy(int(swarm["url"][2].rsplit(":", 1)[1]))
    client = PeerClient((f"http://127.0.0.1:{proxy.port}",), KEY)
    answer = client.ask_all(request, 5.0)[0]
    client.close()
    time.sleep(0.2)
    proxy.server.close()
    assert answer.status == "ok" and len(answer.blob) > 36, answer.detail
    http = proxy.up + proxy.down - len(request) - len(answer.blob)
    assert 0.85 * HTTP_OVERHEAD_BYTES < http <= HTTP_OVERHEAD_BYTES, http
