"""`mcop-edge synth` and `mcop-edge view` as a user runs them: real processes, real files."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("args,message", [
    (["--preset", "huge"], "invalid choice: 'huge'"),
    (["--scenes", "-2"], "--scenes: must be a positive integer, got '-2'"),
    (["--frames", "0"], "--frames: must be a positive integer, got '0'"),
    (["--uavs", "x"], "--uavs: must be a positive integer, got 'x'"),
    (["--workers", "-1"], "--workers: must be a positive integer"),
    (["--seed", "-5"], "--seed: must be a non-negative integer"),
    (["--uavs", "40"], "--uavs must be at most 16"),
    (["--rig", "seven"], "invalid choice: 'seven'"),
    (["--json", "TMP"], "is a folder; give a file name"),
    (["--image-size", "256"], "--image-size: must be two whole numbers of 32 or more, W,H, got '256'"),
    (["--image-size", "16,16"], "--image-size: must be two whole numbers of 32 or more"),
    (["--image-size", "5000,128"], "--image-size must be two whole numbers W,H of 32 to 4096 pixels"),
])
def test_bad_arguments_give_a_clear_error_and_write_nothing(tmp_path, args, message):
    args = [a.replace("TMP", str(tmp_path)) for a in args]
    before = listing(tmp_path)
    r = run("synth", "--out", str(tmp_path / "out"), "--scenes", "1", "--frames", "1", *args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert listing(tmp_path) == before


def test_unwritable_output_is_refused_and_leaves_nothing(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    r = run("synth", "--out", str(blocker / "bench"), "--scenes", "1", "--frames", "1")
    assert r.returncode == 2 and "not a writable folder" in r.stderr
    r = run("synth", "--out", "/proc/mcop-edge-test/bench", "--scenes", "1", "--frames", "1")
    assert r.returncode == 2 and "cannot write to /proc/mcop-edge-test/bench" in r.stderr
    assert not Path("/proc/mcop-edge-test").exists()
    assert listing(tmp_path) == ["a_file"]


def test_existing_folders_are_never_overwritten_by_accident(tmp_path):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.txt").write_text("precious")
    r = run("synth", "--out", str(other), "--scenes", "1", "--frames", "1", "--overwrite")
    assert r.returncode == 2 and "does not hold a benchmark" in r.stderr
    assert (other / "keep.txt").read_text() == "precious"


def test_synth_then_overwrite_then_view(tmp_path):
    out = tmp_path / "data" / "bench"  # parents are created
    r = run("synth", "--out", str(out), "--scenes", "1", "--frames", "1", "--workers", "1", "--preview",
            "--json", str(tmp_path / "figures" / "t.json"), "--quiet")
    assert r.returncode == 0, r.stderr
    assert "wrote 4 UAV-frames" in r.stdout and (out / "preview.png").is_file()
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] > 4 * 128 and sheet.shape[1] > 256 + 3 * 192
    assert '"uav_frames_per_s"' in (tmp_path / "figures" / "t.json").read_text()  # parents made
    r = run("synth", "--out", str(out), "--scenes", "1", "--frames", "1", "--quiet")
    assert r.returncode == 2 and "--overwrite" in r.stderr
    r = run("synth", "--out", str(out), "--scenes", "1", "--frames", "2", "--quiet", "--overwrite")
    assert r.returncode == 0 and (out / "scenes/scene_0000/frame_001").is_dir()
    r = run("view", str(out), "--frame", "1", "--out", str(tmp_path / "f1.png"))
    assert r.returncode == 0 and cv2.imread(str(tmp_path / "f1.png")) is not None
    r = run("view", str(out), "--frame", "5")
    assert r.returncode == 2 and "--frame must be in 0..1" in r.stderr
    r = run("view", str(out), "--scene", "scene_9999")
    assert r.returncode == 2 and "no scene 'scene_9999'" in r.stderr
    r = run("view", str(tmp_path))
    assert r.returncode == 2 and "no index.json" in r.stderr
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []


def test_image_size_renders_the_same_scene_at_another_size(tmp_path):
    from mcop_edge.models.data.source import open_dataset

    runs = {}
    for name, extra in (("preset", []), ("wide", ["--image-size", "96,40"])):
        r = run("synth", "--out", str(tmp_path / name), "--scenes", "1", "--frames", "1", "--workers", "1",
                "--quiet", *extra)
        assert r.returncode == 0, r.stderr
        runs[name] = open_dataset(tmp_path / name)
    wide, preset = runs["wide"], runs["preset"]
    assert wide.image_size == (96, 40) and preset.image_size == (256, 128)
    image = cv2.imread(str(tmp_path / "wide/scenes/scene_0000/frame_000/uav_0/front.jpg"))
    assert image.shape == (40, 96, 3)
    a, b = wide[0], preset[0]
    assert a.images.shape[-3:-1] == (40, 96)
    # the same horizontal field of view: the focal length scales with the width (square pixels)
    fx_wide, fx_preset = a.intrinsics[0, 0, 0, 0], b.intrinsics[0, 0, 0, 0]
    assert abs(fx_wide / fx_preset - 96 / 256) < 1e-6
    assert abs(a.intrinsics[0, 0, 0, 2] - 47.5) < 1e-6 and abs(a.intrinsics[0, 0, 1, 2] - 19.5) < 1e-6  # centred
    # the same town and flight: labels of the ego grid are those of the preset's size
    assert (a.semantics == b.semantics).all()


@pytest.mark.parametrize("workers", ["1", "2"])
def test_interrupted_run_leaves_nothing_partial(tmp_path, workers):
    out = tmp_path / "bench"
    # a shell's background job inherits SIGINT ignored; give the child the default a terminal would
    proc = subprocess.Popen([*CLI, "synth", "--out", str(out), "--scenes", "20", "--workers", workers, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.default_int_handler))
    deadline = time.time() + 120
    while time.time() < deadline and not any("partial" in p.name for p in tmp_path.iterdir()):
        time.sleep(0.1)
    partial = [p for p in tmp_path.iterdir() if "partial" in p.name]
    assert partial, "the generator never started writing"
    while time.time() < deadline and not list(partial[0].rglob("*.jpg")):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    # generous: a cold numba cache compiles the label kernels after the first image, and a compile
    # cannot be interrupted (minutes on a busy 2-core machine)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "interrupted" in err, err[-3000:]  # the traceback, if any
    assert listing(tmp_path) == []
