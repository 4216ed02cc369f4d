"""`mcop-edge annotate`: labels from a labelled cloud of a generated scene reproduce the generator's
labels and masks; annotated boxes bring moving traffic; clouds are read in bounded memory in every
format; meshes are sampled and their interiors filled; a run resumes; a COLMAP set becomes trainable."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.annotate import cloud as C
from mcop_edge.models.data.annotate.voxelize import WorldVoxels, fill_enclosed
from mcop_edge.models.data.reader import DatasetError, SynthDataset
from mcop_edge.models.data.source import open_dataset
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import BUILDING, FREE, GROUND, VEHICLE

from .formats import synth_surface_cloud, write_colmap, write_nuscenes, write_ply

CLI = [sys.executable, "-m", "mcop_edge.service.cli"]


def run(*args):
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def surface_cloud(val_bench, tmp_path_factory):
    """scene_0008's geometry as a labelled surface cloud (binary PLY) and the same as NPZ."""
    xyz, labels = synth_surface_cloud(Path(val_bench["out"]), "scene_0008", 0)
    d = tmp_path_factory.mktemp("cloud")
    np.savez(d / "town.npz", points=xyz.astype(np.float32), labels=labels)
    return write_ply(d / "town.ply", xyz, labels), d / "town.npz"


def test_annotate_reproduces_the_generators_labels_and_masks(val_bench, surface_cloud, tmp_path):
    ply, _ = surface_cloud
    out = tmp_path / "gts"
    args = ("annotate", val_bench["out"], "--cloud", str(ply), "--preset", "tiny", "--world-res", "0.5", "--out",
            str(out), "--scenes", "scene_0008", "--quiet")
    r = run(*args, "--json", str(tmp_path / "summary.json"))
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["uav_frames"] == 4 and summary["points"] == len(np.load(surface_cloud[1])["labels"])
    assert summary["filled_voxels"] > 10_000  # building interiors a surface cloud leaves hollow
    assert json.loads((out / "grid.json").read_text())["shape"] == [64, 64, 16]
    truth = SynthDataset(val_bench["out"]).load("scene_0008", 0, images=False)
    for k in range(4):
        with np.load(out / "scene_0008" / "frame_000" / f"uav_{k}" / "labels.npz") as z:
            sem, cam, swarm = z["semantics"], z["mask_camera"], z["mask_swarm"]
        occupied, occupied_truth = sem != FREE, truth.semantics[k] != FREE
        iou = (occupied & occupied_truth).sum() / (occupied | occupied_truth).sum()
        assert iou >= 0.95, (k, iou)
        assert (sem == truth.semantics[k])[occupied | occupied_truth].mean() >= 0.95
        assert (cam == truth.mask_camera[k]).mean() >= 0.95 and (swarm == truth.mask_swarm[k]).mean() >= 0.95
        assert (swarm >= cam).all()
    # a second run resumes: the scene is done with these settings
    r = run(*args)
    assert r.returncode == 0 and "labelled 0 UAV-frames" in r.stdout and "1 scene already done" in r.stdout
    r = run(*args[:-1], "--world-res", "0.25", "--quiet")
    assert r.returncode == 2 and "annotated with other settings" in r.stderr and "--overwrite" in r.stderr


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian"])
def test_every_cloud_format_reads_the_same_points(surface_cloud, tmp_path, fmt):
    _, npz = surface_cloud
    with np.load(npz) as z:
        xyz, labels = z["points"][:5000].astype(np.float64), z["labels"][:5000]
    path = write_ply(tmp_path / f"c_{fmt}.ply", xyz, labels, fmt=fmt)
    parts = list(C.chunks(path, chunk=1234))
    assert [len(p[0]) for p in parts] == [1234] * 4 + [5000 - 4 * 1234]
    got_xyz, got_labels = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    np.testing.assert_allclose(got_xyz, xyz.astype(np.float32), atol=1e-5)
    assert np.array_equal(got_labels, labels)
    npz_parts = list(C.chunks(npz, chunk=100_000))
    assert sum(len(p[1]) for p in npz_parts) == len(np.load(npz)["labels"])


def test_a_large_cloud_is_streamed_in_bounded_memory(tmp_path):
    n = 3_000_000
    rng = np.random.default_rng(0)
    path = tmp_path / "big.npz"
    np.savez(path, points=rng.uniform(0, 40, (n, 3)), labels=rng.integers(0, 6, n).astype(np.uint8))
    del rng
    vox = WorldVoxels(2.0)
    tracemalloc.start()
    for xyz, labels in C.chunks(path, chunk=100_000):
        vox.add(xyz, labels)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert vox.points == n and len(vox) == 20 ** 3
    assert peak < 40e6, f"peak {peak / 1e6:.0f} MB while the cloud is {n * 32 / 1e6:.0f} MB"


def _box_mesh(x0, x1, y0, y1, z0, z1):
    v = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], np.float64)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def test_a_closed_mesh_is_sampled_and_its_inside_filled(tmp_path):
    box_v, box_f = _box_mesh(2.0, 8.0, 2.0, 6.0, 0.0, 10.0)  # a 6 × 4 × 10 m building on the ground
    ground_v = np.array([[-10, -10, 0], [20, -10, 0], [20, 20, 0], [-10, 20, 0]], np.float64)
    ground_f = np.array([[0, 1, 2], [0, 2, 3]]) + len(box_v)
    verts = np.vstack([box_v, ground_v])
    faces = np.vstack([box_f, ground_f])
    face_labels = np.array([BUILDING] * len(box_f) + [GROUND] * 2)
    path = write_ply(tmp_path / "mesh.ply", verts - [0, 0, 0.01], np.zeros(len(verts), np.uint8), faces=faces,
                     face_labels=face_labels)
    vox = WorldVoxels(1.0)
    for xyz, labels in C.chunks(path, chunk=50_000, spacing=0.5):
        vox.add(xyz, labels)
    mat = vox.dense(np.array([-10.0, -10.0, -1.0]), (30, 30, 14))
    # voxel i holds [i - 10, i - 9) m in x and y, [i - 1, i) m in z: walls at 12 and 18 (x), 12 and 16 (y)
    assert (mat[13:18, 13:16, 1:10] == 0).all()  # hollow before the fill
    assert fill_enclosed(mat) == 5 * 3 * 9
    assert (mat[12:19, 12:17, 1:11] == BUILDING + 1).all()  # walls, roof and the filled inside
    assert (mat[0:10, 0:10, 2:] == 0).all() and (mat[0:10, 0:10, 0] == GROUND + 1).all()  # open ground stays open

    # a sparse scan leaves a one-voxel hole in a wall: the flood kept a voxel off the surfaces stays out
    holed = WorldVoxels(1.0)
    for xyz, labels in C.chunks(path, chunk=50_000, spacing=0.5):
        hole = (xyz[:, 0] < 2.2) & (xyz[:, 1] >= 3.0) & (xyz[:, 1] < 4.0) & (xyz[:, 2] >= 4.0) & (xyz[:, 2] < 5.0)
        holed.add(xyz[~hole], labels[~hole])
    for close, filled in ((1, 5 * 3 * 9), (0, 0)):  # the inside is filled (the hole stays a notch), or the flood gets in
        mat = holed.dense(np.array([-10.0, -10.0, -1.0]), (30, 30, 14))
        assert mat[12, 13, 5] == 0
        assert fill_enclosed(mat, close) == filled


def test_large_images_are_cast_smaller_and_huge_scenes_refused(val_bench, surface_cloud, tmp_path):
    from mcop_edge.models.data.annotate.annotate import GRID_PRESETS, AnnotateConfig, AnnotateError, annotate

    cfg = AnnotateConfig(data=val_bench["out"], cloud=str(surface_cloud[0]), out=str(tmp_path / "gts"),
                         grid=GRID_PRESETS["tiny"], world_res=0.5, scenes=("scene_0008",), max_image_width=128)
    annotate(cfg, progress=False)  # depth cast at 128 × 64 instead of 256 × 128, K scaled
    truth = SynthDataset(val_bench["out"]).load("scene_0008", 0, images=False)
    with np.load(tmp_path / "gts" / "scene_0008" / "frame_000" / "uav_0" / "labels.npz") as z:
        agree = (z["mask_camera"] == truth.mask_camera[0]).mean()
    assert 0.97 < agree < 1.0  # coarser depth: nearly, not exactly, the same visibility
    with pytest.raises(AnnotateError, match=r"scene scene_0008 spans .* world voxels of 0.5 m, more than 1,000"):
        annotate(dataclasses.replace(cfg, out=str(tmp_path / "gts2"), max_box_voxels=1000), progress=False)


def test_bad_clouds_get_an_error_naming_the_file(val_bench, tmp_path):
    bad = tmp_path / "nolabel.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n0 0 0\n")
    for cloud, message in [(tmp_path / "missing.ply", "no cloud file"), (bad, "have no label property"),
                           (tmp_path / "x.las", "a cloud is a .ply or .npz file")]:
        if cloud.suffix == ".las":
            cloud.write_bytes(b"LASF")
        r = run("annotate", val_bench["out"], "--cloud", str(cloud), "--out", str(tmp_path / "o"), "--quiet")
        assert r.returncode == 2 and message in r.stderr and str(cloud) in r.stderr, r.stderr
    far = write_ply(tmp_path / "far.ply", np.array([[0.0, 0.0, 0.0], [1e7, 0.0, 0.0]]), np.array([1, 1]))
    r = run("annotate", val_bench["out"], "--cloud", str(far), "--out", str(tmp_path / "o"), "--quiet")
    assert r.returncode == 2 and "far.ply: a point lies" in r.stderr and "Traceback" not in r.stderr, r.stderr
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro" / "gts").write_text("a file where the label folder should be")
    one = write_ply(tmp_path / "one.ply", np.array([[0.0, 0.0, 0.0]]), np.array([1]))
    r = run("annotate", val_bench["out"], "--cloud", str(one), "--out", str(tmp_path / "ro" / "gts" / "x"), "--quiet")
    assert r.returncode == 2 and "Not a directory" in r.stderr and "Traceback" not in r.stderr, r.stderr
    np.savez(tmp_path / "wrong.npz", xyz=np.zeros((3, 3)))
    r = run("annotate", val_bench["out"], "--cloud", str(tmp_path / "wrong.npz"), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "needs arrays 'points'" in r.stderr


def test_a_colmap_set_annotated_from_its_cloud_trains_and_evaluates(val_bench, surface_cloud, tmp_path):
    ply, _ = surface_cloud
    d = tmp_path / "flights"
    Q = G.rigid(G.rot_z(0.3), [0.0, 0.0, 0.0])
    write_colmap(Path(val_bench["out"]), "scene_0008", d, (0, 1), True, 1.0, Q)
    scenes = [{"name": "a", "split": "train", "timestamps": "timestamps.csv"},
              {"name": "b", "split": "val", "timestamps": "timestamps.csv"}]
    (d / "mcop-dataset.json").write_text(json.dumps({"source": "colmap", "ground_z": 0.0, "scenes": scenes,
                                                     "world_from_colmap": {"rotation": Q[:3, :3].T.tolist()}}))
    r = run("annotate", str(d), "--cloud", str(ply), "--preset", "tiny", "--world-res", "0.5", "--quiet")
    assert r.returncode == 0, r.stderr
    ds = open_dataset(d, "val")
    f = ds[0]
    assert f.semantics.shape == (2, 64, 64, 16) and (f.mask_swarm >= f.mask_camera).all()
    assert set(np.unique(f.semantics)) >= {GROUND, BUILDING, FREE}
    assert f.mask_camera.mean() > 0.05
    r = run("view", str(d), "--scene", "b", "--out", str(tmp_path / "sheet.png"))
    assert r.returncode == 0 and (tmp_path / "sheet.png").stat().st_size > 10_000, r.stderr
    r = run("train", "--data", str(d), "--out", str(tmp_path / "run"), "--max-steps", "1", "--epochs", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    r = run("eval", "--data", str(d), "--checkpoint", str(tmp_path / "run" / "model.pt"), "--quiet")
    assert r.returncode == 0 and "mIoU" in r.stdout, r.stdout + r.stderr


def test_annotated_boxes_bring_the_traffic_a_static_town_cloud_lacks(tiny_bench, tmp_path):
    bench = Path(tiny_bench["out"])
    d = write_nuscenes(bench, "scene_0000", tmp_path / "swarm", (0, 1, 2, 3), labels=False, boxes=True)
    layout = {"uavs": {f"UAV_{k}": {"front": f"UAV_{k}"} for k in range(1, 5)}}
    (d / "mcop-dataset.json").write_text(json.dumps({"source": "nuscenes", "layout": layout,
                                                     "splits": {"train": ["scene_0000"]}}))
    xyz, labels = synth_surface_cloud(bench, "scene_0000", None)  # the town without its vehicles
    write_ply(d / "town.ply", xyz, labels)
    truth = SynthDataset(bench)
    for flag, vehicle_iou in (([], 0.95), (["--no-boxes"], 0.0)):
        out = tmp_path / f"gts{len(flag)}"
        r = run("annotate", str(d), "--cloud", str(d / "town.ply"), "--preset", "tiny", "--world-res", "0.5",
                "--out", str(out), "--quiet", *flag)
        assert r.returncode == 0, r.stderr
        assert ("annotated boxes painted" in r.stdout) == (not flag)
        for frame in range(2):  # the traffic moves between the frames
            g = truth.load("scene_0000", frame, images=False)
            for k in range(4):
                with np.load(out / "scene_0000" / f"scene_0000-s{frame:03d}" / f"UAV_{k + 1}" / "labels.npz") as z:
                    sem = z["semantics"]
                ours, theirs = sem == VEHICLE, g.semantics[k] == VEHICLE
                iou = (ours & theirs).sum() / max((ours | theirs).sum(), 1)
                assert iou >= vehicle_iou if not flag else iou == 0.0, (frame, k, iou)
    ds = open_dataset(d)  # labels elsewhere (--out): the set itself has none yet, and says so
    assert ds.grid is None
    with pytest.raises(DatasetError, match="has no labels yet"):
        ds.load("scene_0000", 0)
