"""nuScenes-format swarms: fixtures written in the published table layout from a generated benchmark,
read back against the poses, intrinsics and labels they were written from; every error names its file;
a training step and an eval run on the fixture."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.descriptor import LAYOUTS, layout_for_channels
from mcop_edge.models.data.nuscenes import NuScenesDataset
from mcop_edge.models.data.reader import DatasetError, SynthDataset
from mcop_edge.models.data.source import ModelInput, detect_source, open_dataset

from .formats import LABEL_MAP, write_nuscenes

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]
TINY_GRID = {"shape": [64, 64, 16], "voxel_size": [1.5625, 1.5625, 1.6]}
LAYOUT = {"name": "two", "uavs": {"UAV_1": {"front": "UAV_1"}, "UAV_2": {"front": "UAV_2"}}}


def two_uav_set(bench: Path, out: Path) -> Path:
    """scene_0000 (train) and scene_0001 (val) of the benchmark, UAVs 0 and 1, Occ3D labels in source ids."""
    for scene in ("scene_0000", "scene_0001"):
        write_nuscenes(bench, scene, out, (0, 1))
    (out / "gts" / "grid.json").write_text(json.dumps(TINY_GRID))
    (out / "label_map.json").write_text(json.dumps(LABEL_MAP))
    (out / "splits.json").write_text(json.dumps({"train": ["scene_0000"], "val": ["scene_0001"]}))
    (out / "mcop-dataset.json").write_text(json.dumps({"source": "nuscenes", "layout": LAYOUT,
                                                       "label_map": "label_map.json"}))
    return out


@pytest.fixture(scope="module")
def nus(tiny_bench, tmp_path_factory):
    return two_uav_set(Path(tiny_bench["out"]), tmp_path_factory.mktemp("nus") / "swarm")


def test_reads_the_poses_intrinsics_images_and_labels_it_was_written_from(nus, tiny_bench):
    truth = SynthDataset(tiny_bench["out"])
    ds = open_dataset(nus)
    assert isinstance(ds, NuScenesDataset) and detect_source(nus) == "nuscenes"
    assert ds.keys == [("scene_0000", 0), ("scene_0000", 1), ("scene_0001", 0), ("scene_0001", 1)]
    assert [k for k in open_dataset(nus, "val").keys] == [("scene_0001", 0), ("scene_0001", 1)]
    assert ds.uav_names == ("UAV_1", "UAV_2") and ds.camera_names == ("front",) and ds.grid.shape == (64, 64, 16)
    for scene, frame in ds.keys:
        f, g = ds.load(scene, frame), truth.load(scene, frame)
        for key in ("intrinsics", "cam_from_ego", "ego_to_pixel", "world_from_ego", "position", "attitude",
                    "altitude"):
            np.testing.assert_allclose(getattr(f, key), getattr(g, key)[:2], atol=1e-9, err_msg=key)
        assert f.timestamp_us == g.timestamp_us
        assert np.array_equal(f.images, g.images[:2]) and f.image_size.tolist() == [[[256, 128]]] * 2
        assert np.array_equal(f.semantics, g.semantics[:2])  # mapped back from the source ids
        assert np.array_equal(f.mask_camera, g.mask_camera[:2]) and np.array_equal(f.mask_lidar, g.mask_camera[:2])
        # no mask_swarm in Occ3D files: the union of the two UAVs' mask_camera, inside what the swarm sees
        assert (f.mask_swarm >= f.mask_camera).all() and f.mask_swarm.sum() > f.mask_camera.sum()
        assert (f.mask_swarm & g.mask_swarm[:2]).sum() / f.mask_swarm.sum() > 0.97


def test_a_built_in_layout_is_found_from_the_channels_and_its_splits_apply(tiny_bench, tmp_path):
    out = tmp_path / "acp"
    for scene in ("scene_0000", "scene_0001"):
        write_nuscenes(Path(tiny_bench["out"]), scene, out, (0, 1, 2, 3), image_size=(1600, 900), source_ids=False)
    ds = open_dataset(out)  # no descriptor: Air-Co-Pred's channels, 1600 × 900, our class ids
    assert ds.layout is LAYOUTS["air-co-pred"] and ds.uav_names == ("UAV_1", "UAV_2", "UAV_3", "UAV_4")
    assert {ds.split_of(s) for s in ("scene_0000", "scene_0001")} == {"train"}  # the first 170 scenes train
    assert ds.grid.voxel_size == (0.4, 0.4, 0.4)  # no grid.json: the layout's voxel on the files' shape
    (out / "gts" / "grid.json").write_text(json.dumps(TINY_GRID))
    fitted = open_dataset(out, fit=ModelInput((256, 128), open_dataset(out).grid))
    f = fitted[0]
    assert f.images.shape == (4, 1, 128, 256, 3) and f.image_size.tolist() == [[[256, 128]]] * 4
    raw = open_dataset(out)[0]
    assert raw.images.shape == (4, 1, 900, 1600, 3)
    # the fitted calibration sees a ground point where the full-size one does, scaled by 0.16, cropped 8 rows
    p = np.array([10.0, -3.0, 0.5, 1.0])
    a, b = raw.ego_to_pixel[0, 0] @ p, f.ego_to_pixel[0, 0] @ p
    np.testing.assert_allclose((a[:2] / a[2] + 0.5) * 0.16 - 0.5 - np.array([0, 8]), b[:2] / b[2], atol=1e-9)


def test_the_uav3d_layout_groups_five_cameras_per_uav():
    channels = {f"CAMERA_{c}_id_{k}" for c in ("FRONT", "LEFT", "BACK", "RIGHT", "BOTTOM") for k in range(5)}
    lay = layout_for_channels(channels, Path("sensor.json"))
    assert lay.name == "uav3d" and lay.camera_names == ("front", "left", "back", "right", "bottom")
    assert lay.uavs[3] == ("uav_3", tuple((c, f"CAMERA_{c.upper()}_id_3") for c in lay.camera_names))
    with pytest.raises(DatasetError, match="lack some of a built-in layout"):
        layout_for_channels(channels - {"CAMERA_BOTTOM_id_4"}, Path("sensor.json"))


def _broken(nus: Path, tmp_path: Path) -> Path:
    out = tmp_path / "broken"
    shutil.copytree(nus, out)
    return out


def _edit(path: Path, fn) -> None:
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


@pytest.mark.parametrize("damage, message", [
    (lambda d: (d / "v1.0-trainval/sample.json").unlink(), r"missing nuScenes table: .*v1.0-trainval/sample.json"),
    (lambda d: _edit(d / "v1.0-trainval/sensor.json", lambda r: r[0].update(channel="CAM_LEFT")),
     r"names camera channels \['UAV_1'\] that .*sensor.json does not have"),
    (lambda d: _edit(d / "v1.0-trainval/sample_data.json", lambda r: r[0].update(ego_pose_token="nope")),
     r"sample_data.json \(record .*\) refers to ego_pose token 'nope', which .*ego_pose.json does not have"),
    (lambda d: _edit(d / "v1.0-trainval/sample.json", lambda r: r[1].update(scene_token="elsewhere")),
     r"sample.json: sample scene_0000-s001 is in the chain of scene scene_0000 but names scene_token 'elsewhere'"),
    (lambda d: _edit(d / "v1.0-trainval/scene.json", lambda r: r[0].update(first_sample_token="gone")),
     r"scene.json \(scene scene_0000\) refers to sample token 'gone'"),
    (lambda d: np.savez(d / "gts/scene_0000/scene_0000-s000/UAV_1/labels.npz", semantics=np.zeros((64, 64, 8), np.uint8),
                        mask_camera=np.zeros((64, 64, 8), bool)),
     r"gts/scene_0000/scene_0000-s000/UAV_1/labels.npz: semantics has shape \(64, 64, 8\), the label grid is"),
    (lambda d: np.savez(d / "gts/scene_0000/scene_0000-s000/UAV_1/labels.npz", semantics=np.full((64, 64, 16), 9, np.uint8),
                        mask_camera=np.zeros((64, 64, 16), bool)),
     r"UAV_1/labels.npz: class ids \[9\] are not in .*label_map.json"),
    (lambda d: (d / "gts/scene_0000/scene_0000-s000/UAV_2/labels.npz").unlink(),
     r"missing label file .*scene_0000-s000/UAV_2/labels.npz \(label it with `mcop-edge annotate`"),
    (lambda d: (d / "label_map.json").write_text('{"0": "tree"}'), r"label_map.json: label_map maps 0 to 'tree'"),
])
def test_damaged_sets_get_an_error_naming_the_file(nus, tmp_path, damage, message):
    d = _broken(nus, tmp_path)
    damage(d)
    with pytest.raises(DatasetError, match=message):
        ds = open_dataset(d)
        ds.load("scene_0000", 0)


def test_unknown_channels_without_a_layout_are_refused(nus, tmp_path):
    d = _broken(nus, tmp_path)
    (d / "mcop-dataset.json").unlink()
    _edit(d / "v1.0-trainval/sensor.json", lambda r: [x.update(channel=f"CAM_{i}") for i, x in enumerate(r)])
    with pytest.raises(DatasetError, match=r"sensor.json: unknown camera channels \['CAM_0', 'CAM_1'\]; name which "
                                           r"cameras make which UAV"):
        open_dataset(d)


def test_a_training_step_and_an_eval_run_on_the_fixture(nus, tmp_path):
    run = tmp_path / "run"
    r = subprocess.run([*CLI, "train", "--data", str(nus), "--out", str(run), "--max-steps", "1", "--epochs", "1",
                        "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "trained 1 steps" in r.stdout or "trained 1 step" in r.stdout
    r = subprocess.run([*CLI, "eval", "--data", str(nus), "--checkpoint", str(run / "model.pt"), "--split", "val",
                        "--json", str(tmp_path / "eval.json"), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    figures = json.loads((tmp_path / "eval.json").read_text())
    assert figures["frames"] == 2 and figures["cv_bytes"]["transmissions"] == 2 * 2
    assert 0.0 <= figures["collaborative_in_mask_swarm"]["miou"] <= 1.0
    # the exported graphs too (onnxruntime, no torch in the chain): the bundled model on the fixture
    zoo = Path(__file__).resolve().parents[2] / "models" / "zoo" / "tiny"
    r = subprocess.run([*CLI, "eval", "--data", str(nus), "--models", str(zoo), "--split", "val", "--json",
                        str(tmp_path / "graphs.json"), "--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    graphs = json.loads((tmp_path / "graphs.json").read_text())
    assert graphs["frames"] == 2 and graphs["blob_bytes"]["received"] == 2 * 2
    assert graphs["collaborative_in_mask_swarm"]["miou"] > 0.15  # the bundled model sees this town (a share)
    r = subprocess.run([*CLI, "view", str(nus), "--scene", "scene_0001", "--frame", "1", "--out",
                        str(tmp_path / "sheet.png")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "sheet.png").stat().st_size > 10_000


def test_the_demo_plays_a_nuscenes_swarm_through_real_daemons(nus, tmp_path):
    from tests.service.test_daemon import free_ports

    port, mav = free_ports(2), free_ports(2, socket.SOCK_DGRAM)  # the demo's two daemons and autopilots
    zoo = Path(__file__).resolve().parents[2] / "models" / "zoo" / "tiny"
    r = subprocess.run([*CLI, "demo", "--data", str(nus), "--models", str(zoo), "--out", str(tmp_path / "demo"),
                        "--frames", "2", "--port", str(port), "--mavlink-port", str(mav), "--json",
                        str(tmp_path / "demo.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads((tmp_path / "demo.json").read_text())
    assert result["scene"] == "scene_0001" and result["uavs"] == 2 and result["frames"] == 2  # the val scene
    assert result["bytes_per_transmission"]["count"] == 2 * 2 and "stopped 4 processes" in r.stdout
    assert 0 < result["miou_alone_in_mask_camera"] <= 100
    # the same frames through the in-process chain of the exported graphs: the daemons' labels agree
    r2 = subprocess.run([*CLI, "eval", "--data", str(nus), "--models", str(zoo), "--split", "val", "--json",
                         str(tmp_path / "graphs.json"), "--quiet"], capture_output=True, text=True, timeout=600)
    graphs = json.loads((tmp_path / "graphs.json").read_text())
    assert abs(graphs["single_in_mask_camera"]["miou"] * 100 - result["miou_alone_in_mask_camera"]) < 0.5, r2.stderr


@pytest.fixture(scope="module")
def five_bench(tmp_path_factory):
    """2 scenes × 1 frame of the five-camera rig, 5 UAVs: UAV3D's shape."""
    from mcop_edge.models.data.synth.generate import SynthConfig, generate

    out = tmp_path_factory.mktemp("five") / "bench"
    return generate(SynthConfig(out=str(out), rig="five", scenes=2, frames=1, seed=5, workers=1), progress=False)


def test_a_uav3d_set_groups_five_cameras_per_uav_and_its_test_tables_are_the_test_split(five_bench, tmp_path):
    bench, out = Path(five_bench["out"]), tmp_path / "uav3d"
    for scene, version in (("scene_0000", "v1.0-trainval"), ("scene_0001", "v1.0-test")):
        write_nuscenes(bench, scene, out, tuple(range(5)), channel="CAMERA_{cam}_id_{k}", uav_name="uav_{k}",
                       version=version, source_ids=False, image_size=(800, 450))
    (out / "gts" / "grid.json").write_text(json.dumps(TINY_GRID))
    ds = open_dataset(out)  # no descriptor: UAV3D's 25 channels, both table folders
    assert ds.layout is LAYOUTS["uav3d"] and ds.camera_names == ("front", "left", "back", "right", "bottom")
    assert [ds.split_of(s) for s in ("scene_0000", "scene_0001")] == ["train", "test"]
    assert open_dataset(out, "test").keys == [("scene_0001", 0)]
    truth = SynthDataset(bench)
    fitted = open_dataset(out, fit=ModelInput((256, 144), ds.grid))
    for scene in ("scene_0000", "scene_0001"):
        f, g, h = ds.load(scene, 0), truth.load(scene, 0), fitted.load(scene, 0)
        assert f.images.shape == (5, 5, 450, 800, 3) and f.image_size.tolist() == [[[800, 450]] * 5] * 5
        for key in ("cam_from_ego", "world_from_ego", "altitude"):
            np.testing.assert_allclose(getattr(f, key), getattr(g, key), atol=1e-9, err_msg=key)
        # 256 × 144 → 800 × 450 → fitted back: the benchmark's own calibration
        np.testing.assert_allclose(h.intrinsics, g.intrinsics, atol=1e-9)
        np.testing.assert_allclose(h.ego_to_pixel, g.ego_to_pixel, atol=1e-7)
        assert h.images.shape == (5, 5, 144, 256, 3) and np.abs(h.images.astype(int) - g.images).mean() < 6
        assert np.array_equal(f.semantics, g.semantics)
