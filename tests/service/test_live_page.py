"""The built-in live page (`GET /`) in headless Chromium against a running `mcop-edge demo --keep`
swarm: the map it shows is the daemon's latest prediction, and it changes with the next frame.
And its data needs the view token or the swarm key when the swarm is signed."""

import io
import json
import re
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mcop_edge.runtime.topdown import top_down
from mcop_edge.service.demo import get, post_form, uav_frame

from .test_daemon import CLI, free_port, free_ports, start_daemon, stop

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium is not installed "
                                                             "(apt-get install chromium)")
MAP = 256  # px: a map picture on the page (service/static/view.css)


def browse(url: str, out: Path | None = None, size=(1180, 560)) -> str:
    """Load `url` in headless Chromium with 4 s of page time: a screenshot to `out`, or the DOM."""
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            f"--window-size={size[0]},{size[1]}", "--virtual-time-budget=4000", "--force-color-profile=srgb"]
    args += [f"--screenshot={out}"] if out else ["--dump-dom"]
    done = subprocess.run(args + [url], capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def png(data: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def find(picture: np.ndarray, shot: np.ndarray) -> tuple[np.ndarray, float]:
    """The window of `shot` that best matches `picture` (template matching), and its mean abs error."""
    scores = cv2.matchTemplate(shot.astype(np.float32), picture.astype(np.float32), cv2.TM_SQDIFF)
    y, x = np.unravel_index(np.argmin(scores), scores.shape)
    window = shot[y:y + picture.shape[0], x:x + picture.shape[1]]
    return window, float(np.abs(window.astype(int) - picture.astype(int)).mean())


@needs_chromium
def test_the_page_shows_the_latest_map_and_follows_the_next_frame(val_bench, tmp_path):
    bench = Path(val_bench["out"])
    port, mav = free_ports(4), free_ports(4, socket.SOCK_DGRAM)
    demo = subprocess.Popen(CLI + ["demo", "--data", str(bench), "--frames", "1", "--out", str(tmp_path / "demo"),
                                   "--port", str(port), "--mavlink-port", str(mav), "--keep"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        lines = []
        while not any("keeping the swarm up" in ln for ln in lines):
            line = demo.stdout.readline()
            assert line, "".join(lines)
            lines.append(line)
        assert f"live pages: {url}/" in "".join(lines)
        browse(url + "/", tmp_path / "a.png")
        shot_a = png((tmp_path / "a.png").read_bytes())
        together_a = png(get(url + "/v1/view/together.png")[1])
        window_a, err_a = find(together_a, shot_a)
        assert err_a < 1.0, f"the page's map is not the daemon's latest (mean error {err_a:.1f})"

        # the next frame: another scene's image and pose for UAV 1, with its peers
        u = uav_frame(bench, "scene_0007", 0, 0)
        status, headers, body = post_form(url + "/predict", {"timestamp_us": str(int(time.time() * 1e6)),
                                                             "pose": u.pose_json, "format": "npz"},
                                          [("images", p) for p in u.images])
        assert status == 200, body[:300]
        with np.load(io.BytesIO(body)) as z:
            labels = z["labels"]
        together_b = png(get(url + "/v1/view/together.png")[1])
        assert np.array_equal(together_b, np.repeat(np.repeat(top_down(labels), 4, 0), 4, 1))  # /predict's map
        browse(url + "/", tmp_path / "b.png")
        window_b, err_b = find(together_b, png((tmp_path / "b.png").read_bytes()))
        assert err_b < 1.0, f"the page did not follow the new frame (mean error {err_b:.1f})"
        changed = (np.abs(window_a.astype(int) - window_b.astype(int)).sum(-1) > 30).mean()
        assert changed > 0.1, f"only {changed:.0%} of the map's pixels changed between the frames"
        state = json.loads(get(url + "/v1/view/state")[1])
        assert state["uav_id"] == 1 and len(state["peers"]) == 3 and state["frame"]["position"][2] > 0
    finally:
        demo.send_signal(signal.SIGTERM)
        out = demo.communicate(timeout=60)[0]
    assert demo.returncode == 0, out
    assert get(url + "/healthz")[0] == 0  # the swarm is down


@needs_chromium
def test_a_signed_swarm_page_needs_a_token_and_never_shows_the_key(val_bench, tmp_path):
    u = uav_frame(Path(val_bench["out"]), "scene_0008", 0, 0)
    port = free_port()
    daemon = start_daemon(tmp_path, 1, port, u.cameras, key="the-swarm-key", view_token="a-view-token")
    url = f"http://127.0.0.1:{port}"
    try:
        assert get(url + "/v1/view/state")[0] == 401
        assert get(url + "/v1/view/together.png")[0] == 401
        for secret in ("a-view-token", "the-swarm-key"):
            assert bearer_get(url + "/v1/view/state", secret)[0] == 200
        assert bearer_get(url + "/v1/view/state", "a-wrong-token")[0] == 401
        assert bearer_get(url + "/v1/view/together.png", "a-view-token")[0] == 404  # no prediction yet
        status, _, body = post_form(url + "/predict", {"timestamp_us": str(int(time.time() * 1e6)),
                                                       "pose": u.pose_json}, [("images", p) for p in u.images])
        assert status == 200, body[:300]
        for path in ("/", "/static/view.js", "/static/view.css"):
            status, page = get(url + path)
            assert status == 200 and b"the-swarm-key" not in page and b"a-view-token" not in page
        dom = browse(url + "/#token=a-view-token")
        assert re.search(r'id="together"[^>]*data-time="\d+"', dom), dom[:3000]
        assert "the-swarm-key" not in dom
        assert "this swarm is signed" in browse(url + "/")
    finally:
        stop(daemon)


def bearer_get(url: str, token: str) -> tuple[int, bytes]:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"}),
                                    timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()
