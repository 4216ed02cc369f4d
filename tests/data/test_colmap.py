"""COLMAP models (text and binary) of a generated scene in a scaled, rotated model frame: the reader
undoes the alignment it is given and returns the cameras the scene was rendered with; flights are
grouped into swarm frames by timestamp or by a list; damaged models get an error naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.colmap import ColmapDataset
from mcop_edge.models.data.colmap_model import read_cameras, read_images, read_points3d
from mcop_edge.models.data.reader import DatasetError, SynthDataset
from mcop_edge.models.data.source import detect_source, open_dataset
from mcop_edge.runtime import geometry as G

from .formats import write_colmap

SCALE = 4.0
COLMAP_FROM_WORLD = G.rigid(G.rot_x(np.pi / 2), [3.0, -2.0, 10.0])  # world up is -y in the model
POINTS = np.array([[1.0, 2.0, 0.3], [-5.0, 4.0, 0.1], [0.0, 0.0, 12.0], [7.0, -1.0, 0.2]])


def descriptor(**extra) -> dict:
    R = COLMAP_FROM_WORLD[:3, :3]
    return {"source": "colmap", "name": "town", "split": "val", "ground_z": 0.0, "timestamps": "timestamps.csv",
            "world_from_colmap": {"scale": SCALE, "up": [0, -1, 0], "translation": (-R.T @ COLMAP_FROM_WORLD[:3, 3]).tolist()},
            **extra}


@pytest.fixture(scope="module", params=["bin", "txt"])
def model(request, tiny_bench, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"colmap_{request.param}") / "flights"
    write_colmap(Path(tiny_bench["out"]), "scene_0000", out, (0, 1), request.param == "bin", SCALE, COLMAP_FROM_WORLD,
                 points=POINTS)
    (out / "mcop-dataset.json").write_text(json.dumps(descriptor()))
    return out


def test_cameras_and_poses_are_those_the_scene_was_rendered_with(model, tiny_bench):
    ds = open_dataset(model)
    truth = SynthDataset(tiny_bench["out"])
    assert isinstance(ds, ColmapDataset) and detect_source(model) == "colmap"
    assert ds.scene_frames() == {"town": 2} and ds.uav_names == ("uav_0", "uav_1") and ds.split_of("town") == "val"
    for frame in range(2):
        p, g = ds.poses("town", frame), truth.load("scene_0000", frame, images=False, labels=False)
        assert p.timestamp_us == g.timestamp_us
        for k in range(2):
            w_c = g.world_from_ego[k] @ np.linalg.inv(g.cam_from_ego[k, 0])
            np.testing.assert_allclose(p.world_from_cam(k, 0), w_c, atol=1e-9)  # scale and rotation undone
            np.testing.assert_allclose(p.intrinsics[k, 0], g.intrinsics[k, 0], atol=1e-12)  # COLMAP's +0.5 undone
            np.testing.assert_allclose(p.position[k], g.position[k], atol=1e-9)
            np.testing.assert_allclose(p.altitude[k], g.altitude[k], atol=1e-9)
            # the ego grid faces where the camera looks: the body's yaw up to the pitch and roll jitter
            assert abs(np.degrees(np.angle(np.exp(1j * (p.attitude[k, 0] - g.attitude[k, 0]))))) < 6
            assert p.world_from_ego[k][2, 3] == 0.0 and np.allclose(p.world_from_ego[k][:3, 2], [0, 0, 1])


def test_the_three_files_read_the_same_in_text_and_binary(tiny_bench, tmp_path):
    folders = {}
    for binary in (True, False):
        out = tmp_path / ("bin" if binary else "txt")
        write_colmap(Path(tiny_bench["out"]), "scene_0000", out, (0, 1), binary, SCALE, COLMAP_FROM_WORLD,
                     points=POINTS)
        folders[binary] = out / "sparse" / "0"
    assert read_cameras(folders[True]) == read_cameras(folders[False])
    assert read_images(folders[True]) == read_images(folders[False])
    for folder in folders.values():
        xyz, rgb = read_points3d(folder)
        np.testing.assert_allclose(xyz * SCALE, POINTS @ COLMAP_FROM_WORLD[:3, :3].T + COLMAP_FROM_WORLD[:3, 3], atol=1e-12)
        assert rgb.tolist() == [[128, 128, 128]] * 4
    cams = read_cameras(folders[True])
    assert sorted(cams) == [1, 2] and cams[1].model == "PINHOLE" and (cams[1].width, cams[1].height) == (256, 128)


def test_frames_from_a_list_and_ground_from_the_points(model):
    listed = descriptor(frames=[["uav_1/frame_001.jpg", "uav_0/frame_001.jpg"]], flights={"b": "uav_1/", "a": "uav_0/"},
                        ground_z="auto")
    del listed["timestamps"]
    (model / "listed.json").write_text(json.dumps(listed))
    ds = open_dataset(model / "listed.json")
    assert ds.scene_frames() == {"town": 1} and ds.uav_names == ("b", "a")  # the descriptor's order
    assert ds.image_paths("town", 0) == [[model / "images/uav_1/frame_001.jpg"], [model / "images/uav_0/frame_001.jpg"]]
    assert ds.ground_z == pytest.approx(np.percentile(POINTS[:, 2], 2))


def test_timestamps_that_do_not_line_up_leave_no_frame(model, tmp_path):
    d = tmp_path / "late"
    shutil.copytree(model, d)
    rows = [line.split(",") for line in (model / "timestamps.csv").read_text().splitlines()]

    def shift_second_flight(us: int) -> None:
        (d / "timestamps.csv").write_text("".join(f"{n},{int(t) + (us if n.startswith('uav_1') else 0)}\n"
                                                  for n, t in rows))

    shift_second_flight(10_000_000)  # frames are 0.5 s apart: the second flight's clock is 10 s off
    with pytest.raises(DatasetError, match="groups no swarm frame"):
        open_dataset(d)
    shift_second_flight(200_000)  # within max_dt_s (0.25 s)
    assert open_dataset(d).scene_frames() == {"town": 2}
    (d / "mcop-dataset.json").write_text(json.dumps(descriptor(max_dt_s=0.1)))
    with pytest.raises(DatasetError, match="groups no swarm frame"):
        open_dataset(d)


def _damage_camera_model(d: Path) -> None:
    txt = d / "sparse/0/cameras.txt"
    if txt.is_file():
        txt.write_text(txt.read_text().replace("PINHOLE 256 128", "SIMPLE_RADIAL 256 128").replace(" 64.0", ""))
        lines = [ln for ln in txt.read_text().splitlines() if not ln.startswith("#")]
        txt.write_text("".join(" ".join(ln.split()[:4] + ["100.0", "128.5", "64.5", "0.01"]) + "\n" for ln in lines))
    else:
        data = bytearray((d / "sparse/0/cameras.bin").read_bytes())
        data[12:16] = (2).to_bytes(4, "little")  # first camera: SIMPLE_RADIAL (4 params, like PINHOLE)
        (d / "sparse/0/cameras.bin").write_bytes(bytes(data))


@pytest.mark.parametrize("damage, message", [
    (lambda d: [p.unlink() for p in (d / "sparse/0").glob("images.*")], r"holds no COLMAP model"),
    (_damage_camera_model, r"camera 1 is SIMPLE_RADIAL, which has lens distortion; undistort"),
    (lambda d: (d / "mcop-dataset.json").write_text(json.dumps(descriptor(world_from_colmap={"scale": -1}))),
     r"world_from_colmap must have a positive scale"),
    (lambda d: (d / "mcop-dataset.json").write_text(json.dumps(descriptor(flights={"a": "nope/"}))),
     r"no image name starts with 'nope/'"),
    (lambda d: (d / "mcop-dataset.json").write_text(json.dumps(descriptor(frames=[["uav_0/frame_000.jpg"]]))),
     r"frame 0 must list 2 image names"),
])
def test_damaged_models_get_an_error_naming_the_file(model, tmp_path, damage, message):
    d = tmp_path / "broken"
    shutil.copytree(model, d)
    damage(d)
    with pytest.raises(DatasetError, match=message):
        ds = open_dataset(d)
        ds.poses("town", 0)


def test_a_truncated_binary_model_is_refused(tiny_bench, tmp_path):
    out = tmp_path / "cut"
    write_colmap(Path(tiny_bench["out"]), "scene_0000", out, (0, 1), True, SCALE, COLMAP_FROM_WORLD)
    path = out / "sparse/0/images.bin"
    path.write_bytes(path.read_bytes()[:150])
    with pytest.raises(DatasetError, match=r"images.bin ends early at byte"):
        read_images(out / "sparse/0")
