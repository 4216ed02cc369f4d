"""`mcop-edge serve --foxglove PORT` as a real process, watched by a real Foxglove WebSocket
client: the VoxelGrid it decodes is the `/predict` labels, the BEV grids are the request, support
and received cells of that answer, the transforms are the UAV's pose in the world frame, and the
camera image is the one the model saw."""

import io
import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mcop_edge.runtime.images import fit_to_model
from mcop_edge.runtime.manifest import read_manifest
from mcop_edge.runtime.pose import rotation_to_quaternion
from mcop_edge.service.demo import get, post_form, uav_frame
from mcop_edge.service.pose_field import parse_pose

from .test_daemon import MODELS, free_port, start_daemon, stop

pytest.importorskip("foxglove", reason="the foxglove extra is not installed")
from .foxglove_client import FoxgloveClient  # noqa: E402

TOPICS = ["/uav1/tf", "/uav1/labels", "/uav1/request", "/uav1/support", "/uav1/received", "/uav1/camera", "/uav1/peers"]


def foxglove_port(url: str) -> int:
    """The port a daemon's Foxglove server bound, from its /v1/info."""
    info = json.loads(get(url + "/v1/info")[1])
    assert info["foxglove"]["host"] == "127.0.0.1", info["foxglove"]
    return info["foxglove"]["port"]


def relay_port_from_log(proc, log: Path, timeout: float = 30.0) -> int:
    """The port `foxglove-relay --port 0` bound, from the line it prints once its server is up."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        found = re.search(r"ws://127\.0\.0\.1:(\d+) relays", log.read_text())
        if found:
            return int(found.group(1))
        assert proc.poll() is None, f"the relay exited with {proc.returncode}: {log.read_text()}"
        time.sleep(0.1)
    raise AssertionError(f"the relay did not come up in {timeout:g} s: {log.read_text()}")


def test_foxglove_client_decodes_what_predict_answered(val_bench, tmp_path):
    bench = Path(val_bench["out"])
    ufs = [uav_frame(bench, "scene_0008", 0, k) for k in range(2)]
    ports = [free_port(), free_port()]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    procs = [start_daemon(tmp_path, 1, ports[0], ufs[0].cameras, [urls[1]], foxglove=0),
             start_daemon(tmp_path, 2, ports[1], ufs[1].cameras, [urls[0]])]
    try:
        fox = foxglove_port(urls[0])  # 0 picked a free port, which /v1/info shows
        assert fox > 0
        client = FoxgloveClient(f"ws://127.0.0.1:{fox}")
        client.wait_for_topics(TOPICS)
        client.subscribe(TOPICS)
        time.sleep(0.3)  # the subscription reaches the server before the frame
        t_us = int(time.time() * 1e6)
        status, _, body = post_form(urls[1] + "/v1/frame", {"timestamp_us": str(t_us), "pose": ufs[1].pose_json},
                                    [("images", p) for p in ufs[1].images])
        assert status == 200, body
        status, _, body = post_form(urls[0] + "/predict", {"timestamp_us": str(t_us), "pose": ufs[0].pose_json,
                                                           "format": "npz"}, [("images", p) for p in ufs[0].images])
        assert status == 200, body[:300]
        with np.load(io.BytesIO(body)) as z:
            answer = {k: z[k] for k in z.files}
        got = client.collect(TOPICS)
        client.close()
    finally:
        for p in procs:
            stop(p)

    grid = got["/uav1/labels"][-1]
    X, Y, Z = answer["labels"].shape
    assert (grid.column_count, grid.row_count, grid.frame_id) == (X, Y, "uav1")
    assert grid.timestamp.seconds * 10**6 + grid.timestamp.nanos // 1000 == t_us
    fields = {f.name: f.offset for f in grid.fields}
    cells = np.frombuffer(grid.data, np.uint8).reshape(Z, Y, X, grid.cell_stride)
    assert np.array_equal(cells[..., fields["class"]].transpose(2, 1, 0), answer["labels"])
    assert (cells[..., fields["alpha"]] == 0).sum() == (answer["labels"] == 6).sum()  # free is transparent
    assert (grid.pose.position.x, grid.pose.position.y) == (-50.0, -50.0)  # the grid's lower corner, 100 m across

    for name in ("request", "support", "received"):
        msg = got[f"/uav1/{name}"][-1]
        mask = np.frombuffer(msg.data, np.uint8).reshape(-1, msg.column_count).astype(bool)
        assert np.array_equal(mask, answer["received_mask" if name == "received" else name]), name
    assert answer["received_mask"].any(), "the peer sent nothing: the received grid proves little"

    pose = parse_pose(ufs[0].pose_json, None, t_us)
    tf = {t.child_frame_id: t for t in got["/uav1/tf"][-1].transforms}
    body_tf = tf["uav1/body"]
    assert body_tf.parent_frame_id == "world"
    assert np.allclose([body_tf.translation.x, body_tf.translation.y, body_tf.translation.z], pose.position, atol=1e-4)
    w, x, y, z = rotation_to_quaternion(pose.rotation)
    q = body_tf.rotation
    assert abs(abs(np.dot([q.w, q.x, q.y, q.z], [w, x, y, z])) - 1) < 1e-6
    ego = tf["uav1"]
    assert np.allclose([ego.translation.x, ego.translation.y, ego.translation.z], [*pose.position[:2], 0.0], atol=1e-4)

    image = got["/uav1/camera"][-1]
    seen = np.frombuffer(image.data, np.uint8).reshape(image.height, image.width, 3)
    upload = cv2.cvtColor(cv2.imread(str(ufs[0].images[0])), cv2.COLOR_BGR2RGB)
    # what the model saw: the upload fitted to the model's image size
    fitted, _ = fit_to_model(upload, np.eye(3), read_manifest(MODELS).image_size)
    assert image.encoding == "rgb8" and seen.shape == fitted.shape
    assert np.abs(seen.astype(int) - fitted.astype(int)).mean() < 1.0

    peers = got["/uav1/peers"][-1]
    assert peers["uav_id"] == 1 and peers["peers"][0]["status"] == "ok" and peers["peers"][0]["cells"] > 0


def test_a_taken_foxglove_port_is_a_clear_error(tmp_path):
    import socket
    import subprocess

    from .test_daemon import CLI, MODELS

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        out = subprocess.run(CLI + ["serve", "--models", MODELS, "--port", str(free_port()), "--foxglove",
                                    str(taken)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "cannot start the Foxglove server" in out.stderr, out.stderr


def test_the_relay_merges_two_daemons_into_one_server(val_bench, tmp_path):
    """Two daemons with their own Foxglove servers, `mcop-edge foxglove-relay` as a process in front
    of both: one client of the relay decodes each UAV's labels as its /predict answered them."""
    import subprocess

    from .test_daemon import CLI

    bench = Path(val_bench["out"])
    ufs = [uav_frame(bench, "scene_0008", 0, k) for k in range(2)]
    ports = [free_port(), free_port()]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    # Every Foxglove server binds port 0 and says which port it got: no port is picked here and
    # bound later, where another process may take it in between.
    procs = [start_daemon(tmp_path, k + 1, ports[k], ufs[k].cameras, [urls[1 - k]], foxglove=0) for k in range(2)]
    relay_log = tmp_path / "relay.log"
    try:
        fox = [foxglove_port(u) for u in urls]
        with relay_log.open("w") as log:
            procs.append(subprocess.Popen(CLI + ["foxglove-relay", "--port", "0", "--source", f"ws://127.0.0.1:{fox[0]}",
                                                 "--source", f"ws://127.0.0.1:{fox[1]}"],
                                          stdout=log, stderr=subprocess.STDOUT, text=True))
        relay_port = relay_port_from_log(procs[-1], relay_log)
        topics = ["/uav1/labels", "/uav2/labels", "/uav1/tf", "/uav2/tf"]
        deadline = time.time() + 20
        while True:  # the relay learns the sources' channels
            try:
                client = FoxgloveClient(f"ws://127.0.0.1:{relay_port}")
                client.wait_for_topics(topics, timeout=5)
                break
            except (OSError, TimeoutError):
                assert time.time() < deadline and procs[-1].poll() is None, \
                    f"the relay did not advertise {topics}: {relay_log.read_text()}"
                time.sleep(0.3)
        client.subscribe(topics)
        time.sleep(0.5)  # our subscription reaches the relay
        t_us = int(time.time() * 1e6)
        labels = {}
        for k in range(2):
            status, _, body = post_form(urls[k] + "/predict", {"timestamp_us": str(t_us), "pose": ufs[k].pose_json,
                                                               "format": "npz", "collaborate": "false"},
                                        [("images", p) for p in ufs[k].images])
            assert status == 200, body[:300]
            with np.load(io.BytesIO(body)) as z:
                labels[k + 1] = z["labels"]
        got = client.collect(topics, timeout=15)
        client.close()
    finally:
        for p in procs:
            stop(p)
    for k in (1, 2):
        grid = got[f"/uav{k}/labels"][-1]
        X, Y, Z = labels[k].shape
        cells = np.frombuffer(grid.data, np.uint8).reshape(Z, Y, X, grid.cell_stride)
        assert np.array_equal(cells[..., 0].transpose(2, 1, 0), labels[k]), k
        assert {t.child_frame_id for t in got[f"/uav{k}/tf"][-1].transforms} == {f"uav{k}", f"uav{k}/body"}
    assert not np.array_equal(labels[1], labels[2])


def test_the_shipped_layout_is_the_generated_one():
    from mcop_edge.service.foxglove_layout import swarm_layout

    layout = Path(__file__).resolve().parents[2] / "deploy" / "foxglove" / "swarm-layout.json"
    shipped = json.loads(layout.read_text())
    assert shipped == swarm_layout(4)
    text = json.dumps(shipped)
    for k in range(1, 5):
        assert f"/uav{k}/labels" in text and f"/uav{k}/camera" in text
