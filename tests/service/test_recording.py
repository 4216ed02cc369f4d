"""Flight recording (`serve --record`) and `mcop-edge replay`, with real daemons: a recorded flight
opens with the nuScenes reader with the poses and calibration the daemon used, replaying the two
UAVs' recordings into fresh daemons gives the live run's labels, a SIGKILL in the middle of a
recording leaves a readable dataset once a recorder opens it again, and space stays bounded."""

import http.client
import io
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.nuscenes import NuScenesDataset
from mcop_edge.runtime.pose import Camera
from mcop_edge.service.config import CameraConfig
from mcop_edge.service.demo import post_form, uav_frame
from mcop_edge.service.flight_replay import replay
from mcop_edge.service.pose_field import parse_pose
from mcop_edge.service.recorder import RecordedCamera, Recorder, journal_entries, scenes_of

from .test_daemon import CLI, free_port, start_daemon, stop

SCENES = ("scene_0007", "scene_0008")  # two "frames" of the flight


def fly(urls, ufs, t0):
    """For each frame: UAV 2 posts it, UAV 1 predicts with peers and alone; UAV 1's labels."""
    labels = []
    for f, frame in enumerate(ufs):
        t_us = t0 + f * 500_000
        status, _, body = post_form(urls[1] + "/v1/frame", {"timestamp_us": str(t_us), "pose": frame[1].pose_json},
                                    [("images", p) for p in frame[1].images])
        assert status == 200, body
        for collab in ("true", "false"):
            status, _, body = post_form(urls[0] + "/predict", {"timestamp_us": str(t_us), "pose": frame[0].pose_json,
                                                               "format": "npz", "collaborate": collab},
                                        [("images", p) for p in frame[0].images])
            assert status == 200, body[:300]
            with np.load(io.BytesIO(body)) as z:
                labels.append(z["labels"])
    return labels


def test_record_read_replay_gives_the_live_labels(val_bench, tmp_path):
    bench = Path(val_bench["out"])
    ufs = [[uav_frame(bench, s, 0, k) for k in range(2)] for s in SCENES]
    cams = [ufs[0][k].cameras for k in range(2)]
    rec = [tmp_path / "rec1", tmp_path / "rec2"]
    ports = [free_port(), free_port()]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    procs = [start_daemon(tmp_path, k + 1, ports[k], cams[k], [urls[1 - k]], record=str(rec[k])) for k in range(2)]
    try:
        live = fly(urls, ufs, int(time.time() * 1e6))
    finally:
        for p in procs:
            stop(p)  # SIGTERM: the recorders write what is queued and their tables

    # read: the nuScenes reader, with the daemon's own pose and calibration
    ds = NuScenesDataset(rec[0])
    (scene, frames), = ds.scene_frames().items()
    assert frames == 4  # two predictions (with peers, alone) per frame
    cc = CameraConfig(**{k: v for k, v in cams[0][0].items() if k in ("name", "width", "height", "yaw_deg",
                                                                     "pitch_down_deg")},
                      K=tuple(tuple(r) for r in cams[0][0]["K"]), hfov_deg=None)
    for i in range(frames):
        poses = ds.poses(scene, i)
        sent = parse_pose(ufs[i // 2][0].pose_json, None, 0)
        assert np.allclose(poses.position[0], sent.position)
        assert np.allclose(poses.intrinsics[0, 0], cc.intrinsics())
        want = sent.world_from_body() @ Camera(cc.intrinsics(), cc.camera().body_from_camera).body_from_camera
        assert np.allclose(poses.world_from_cam(0, 0), want, atol=1e-9)
        assert ds.image_paths(scene, i)[0][0].read_bytes() == ufs[i // 2][0].images[0].read_bytes()
    blobs = sorted((rec[0] / "journal" / scene).glob("*.blobs.json"))
    assert len(blobs) == 2 and all(json.loads(b.read_text())[0]["bytes"] > 36 for b in blobs)  # peers' blobs kept

    # replay both recordings into fresh daemons: the same labels, call for call
    ports = [free_port(), free_port()]
    urls = [f"http://127.0.0.1:{p}" for p in ports]
    procs = [start_daemon(tmp_path, k + 1, ports[k], cams[k], [urls[1 - k]]) for k in range(2)]
    try:
        results = replay([(str(rec[0]), urls[0]), (str(rec[1]), urls[1])], speed=None)
    finally:
        for p in procs:
            stop(p)
    assert all(r["status"] == 200 for r in results)
    replayed = [r["labels"] for r in results if r["uav_id"] == 1]
    assert len(replayed) == len(live) == 4
    for a, b in zip(live, replayed):
        assert np.array_equal(a, b)
    assert not np.array_equal(live[0], live[1]), "with peers equals alone: the replay proves little"


def test_a_sigkill_mid_recording_leaves_a_readable_dataset(val_bench, tmp_path):
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    rec, port = tmp_path / "rec", free_port()
    daemon = start_daemon(tmp_path, 1, port, u.cameras, record=str(rec))
    url = f"http://127.0.0.1:{port}"
    stop_posting = threading.Event()

    def post_frames():
        while not stop_posting.is_set():
            try:
                post_form(url + "/v1/frame", {"timestamp_us": str(int(time.time() * 1e6)), "pose": u.pose_json},
                          [("images", p) for p in u.images], timeout=5)
            except (OSError, http.client.HTTPException):  # the daemon was killed under it
                return

    poster = threading.Thread(target=post_frames, daemon=True)
    poster.start()
    deadline = time.time() + 60
    while len(list(rec.glob("journal/*/[0-9]*.json"))) < 13:  # past the table rebuild at frame 10
        assert time.time() < deadline
        time.sleep(0.05)
    os.kill(daemon.pid, signal.SIGKILL)
    daemon.wait(timeout=10)
    stop_posting.set()
    poster.join(timeout=10)
    (scene,) = scenes_of(rec)
    committed = len(journal_entries(rec, scene))
    stale = NuScenesDataset(rec).scene_frames()[scene]
    assert stale < committed, "the tables were already up to date: the kill came at a quiet moment"

    daemon = start_daemon(tmp_path, 1, free_port(), u.cameras, record=str(rec))  # repairs and rebuilds on start
    stop(daemon)
    ds = NuScenesDataset(rec)
    assert ds.scene_frames()[scene] == committed
    assert not list(rec.rglob(".tmp-*"))
    for i in range(committed):
        assert ds.image_paths(scene, i)[0][0].read_bytes() == u.images[0].read_bytes()


def test_space_is_bounded_oldest_scenes_first(tmp_path):
    cam = lambda n: [RecordedCamera("front", bytes([n % 256]) * 100_000, np.eye(3), (256, 128), np.eye(4))]  # noqa
    first = Recorder(tmp_path, 1, ("front",), (256, 128), "ab" * 32, max_bytes=1_000_000, log=lambda m: None)
    for n in range(4):
        first.frame(n, {"kind": "frame"}, cam(n), np.eye(4), None, None)
    first.close()
    time.sleep(1.1)  # the next scene's name has the next second
    logs = []
    second = Recorder(tmp_path, 1, ("front",), (256, 128), "ab" * 32, max_bytes=1_000_000, log=logs.append)
    for n in range(12):
        second.frame(100 + n, {"kind": "frame"}, cam(n), np.eye(4), None, None)
        time.sleep(0.05)
    second.close()
    scenes = scenes_of(tmp_path)
    assert scenes == [second.scene], scenes  # the first flight went for space
    assert any("paused" in m for m in logs)  # and this one stopped at the limit rather than eat itself
    assert 6 <= len(journal_entries(tmp_path, second.scene)) < 12
    size = sum(p.stat().st_size for p in tmp_path.rglob("*") if p.is_file())
    assert size < 1_000_000 + 200_000
    with pytest.raises(ValueError, match="recording of UAV 1"):
        Recorder(tmp_path, 2, ("front",), (256, 128), "ab" * 32)


def test_a_long_flight_keeps_its_tables_close_behind_and_complete_at_the_end(tmp_path):
    cam = [RecordedCamera("front", b"\xff\xd8" + bytes(200), np.eye(3), (256, 128), np.eye(4))]
    rec = Recorder(tmp_path, 1, ("front",), (256, 128), "ab" * 32, log=lambda m: None)
    n = 0
    while n < 150:
        if rec.frame(n, {"kind": "frame"}, cam, np.eye(4), None, None) is not None:
            n += 1
        time.sleep(0.005)
    deadline = time.time() + 30
    while len(journal_entries(tmp_path, rec.scene)) < 150:  # the writer catches up
        assert time.time() < deadline
        time.sleep(0.05)
    time.sleep(0.2)
    during = NuScenesDataset(tmp_path).scene_frames()[rec.scene]
    # rebuilt every 10 frames, then every tenth of the flight: never more than 15 behind at 150
    assert 150 - 15 <= during < 150, during
    rec.close()
    assert NuScenesDataset(tmp_path).scene_frames()[rec.scene] == 150


def test_replay_refuses_what_is_not_a_recording(tmp_path):
    out = subprocess.run(CLI + ["replay", str(tmp_path), "--url", "http://127.0.0.1:1"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "is not an mcop-edge recording" in out.stderr, out.stderr
    out = subprocess.run(CLI + ["replay", str(tmp_path), str(tmp_path), "--url", "http://127.0.0.1:1"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "one --url per recording" in out.stderr, out.stderr


@pytest.mark.slow
def test_annotate_labels_a_recording_as_it_labels_the_source(val_bench, tmp_path):
    """Record UAV 2 flying scene_0008 through a daemon, then `mcop-edge annotate` the recording with
    the scene's labelled surface cloud: its labels are the generator's for that UAV."""
    from mcop_edge.models.data.reader import SynthDataset
    from mcop_edge.runtime.classes import FREE

    from ..data.formats import synth_surface_cloud, write_ply

    bench = Path(val_bench["out"])
    u = uav_frame(bench, "scene_0008", 0, 2)
    rec, port = tmp_path / "rec", free_port()
    daemon = start_daemon(tmp_path, 3, port, u.cameras, record=str(rec))
    try:
        status, _, body = post_form(f"http://127.0.0.1:{port}/v1/frame", {
            "timestamp_us": str(int(time.time() * 1e6)), "pose": u.pose_json}, [("images", p) for p in u.images])
        assert status == 200, body
    finally:
        stop(daemon)
    xyz, labels = synth_surface_cloud(bench, "scene_0008", 0)
    ply = write_ply(tmp_path / "town.ply", xyz, labels)
    out = subprocess.run(CLI + ["annotate", str(rec), "--cloud", str(ply), "--preset", "tiny", "--world-res", "0.5",
                                "--quiet"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    (scene,) = scenes_of(rec)
    got = NuScenesDataset(rec).load(scene, 0, images=False)
    truth = SynthDataset(bench).load("scene_0008", 0, images=False)
    occupied, occupied_truth = got.semantics[0] != FREE, truth.semantics[2] != FREE
    iou = (occupied & occupied_truth).sum() / (occupied | occupied_truth).sum()
    assert iou >= 0.95, iou
    assert (got.semantics[0] == truth.semantics[2])[occupied | occupied_truth].mean() >= 0.95
    assert (got.mask_camera[0] == truth.mask_camera[2]).mean() >= 0.95
