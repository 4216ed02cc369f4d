"""The generated benchmark: determinism, classes, visibility and calibration geometry."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data import SynthDataset
from mcop_edge.models.data.synth.generate import SynthConfig, generate, scene_town
from mcop_edge.models.data.synth.presets import get_preset
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import FREE, NUM_CLASSES
from mcop_edge.runtime.grid import EgoGrid


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_bytes_whatever_the_workers(tiny_bench, tiny_bench_two_workers):
    a, b = _files(Path(tiny_bench["out"])), _files(Path(tiny_bench_two_workers["out"]))
    assert a.keys() == b.keys() and len(a) > 20
    assert all(a[k] == b[k] for k in a)


def test_other_seed_gives_another_benchmark(tiny_bench, tmp_path):
    other = generate(SynthConfig(out=str(tmp_path / "b"), scenes=1, frames=1, seed=8), progress=False)
    name = "scenes/scene_0000/frame_000/uav_0/front.jpg"
    assert (Path(other["out"]) / name).read_bytes() != (Path(tiny_bench["out"]) / name).read_bytes()


def test_index_lists_scenes_splits_preset_and_version(tiny_bench):
    index = json.loads((Path(tiny_bench["out"]) / "index.json").read_text())
    assert index["generator"] == "mcop-edge-synth" and index["version"] == "1.0" and index["preset"] == "tiny"
    assert [s["name"] for s in index["scenes"]] == ["scene_0000", "scene_0001"]
    assert index["grid"]["shape"] == [64, 64, 16] and index["cameras"] == ["front"]
    assert sum(index["splits"].values()) == 2


def test_reader_returns_the_whole_swarm_as_arrays(tiny_bench):
    ds = SynthDataset(tiny_bench["out"])
    assert len(ds) == 4
    f = ds[0]
    K = 4
    assert f.images.shape == (K, 1, 128, 256, 3) and f.images.dtype == np.uint8
    assert f.intrinsics.shape == (K, 1, 3, 3) and f.ego_to_pixel.shape == (K, 1, 4, 4)
    assert f.world_from_ego.shape == (K, 4, 4) and f.altitude.shape == (K,)
    assert f.semantics.shape == (K, 64, 64, 16) and f.semantics.dtype == np.uint8
    assert f.mask_camera.dtype == bool and f.mask_swarm.dtype == bool
    assert np.all((f.altitude >= 45) & (f.altitude <= 65))
    for k in range(K):  # ego_to_pixel is pad(K) · cam_from_ego
        assert np.allclose(f.ego_to_pixel[k, 0], G.ego_to_pixel(f.intrinsics[k, 0], f.cam_from_ego[k, 0]))
    assert len(SynthDataset(tiny_bench["out"], split="train")) + len(SynthDataset(tiny_bench["out"], split="val")) \
        + len(SynthDataset(tiny_bench["out"], split="test")) == 4


def test_every_class_occurs_in_every_scene(tiny_bench):
    ds = SynthDataset(tiny_bench["out"])
    for scene in ("scene_0000", "scene_0001"):
        counts = sum(np.bincount(ds.load(scene, f).semantics.ravel(), minlength=NUM_CLASSES) for f in range(2))
        assert np.all(counts > 0), counts


def test_visibility_is_neither_empty_nor_full_and_the_swarm_sees_more(tiny_bench):
    ds = SynthDataset(tiny_bench["out"])
    for i in range(len(ds)):
        f = ds[i]
        for k in range(f.num_uavs):
            cam, swarm = f.mask_camera[k], f.mask_swarm[k]
            assert 0.05 < cam.mean() < 0.6 and swarm.mean() < 0.98
            assert np.all(swarm[cam])  # what the UAV sees, the swarm sees
            assert swarm.sum() > 1.5 * cam.sum()  # the other UAVs fill in a lot
            assert (f.semantics[k][cam] != FREE).any()  # surfaces are observed, not only air


def test_vehicles_move_and_uavs_drift_between_frames(tiny_bench):
    ds = SynthDataset(tiny_bench["out"])
    a, b = ds.load("scene_0000", 0), ds.load("scene_0000", 1)
    assert b.timestamp_us - a.timestamp_us == 500_000
    assert not np.allclose(a.position, b.position)
    town = scene_town([7, 0, _attempt(tiny_bench, "scene_0000")], "tiny")
    v0, v1 = town.volume_at(0.0).mat, town.volume_at(0.5).mat
    assert (v0 != v1).sum() > 100  # moving vehicles changed the scene


def _attempt(bench, scene: str) -> int:
    return json.loads((Path(bench["out"]) / "scenes" / scene / "scene.json").read_text())["seed"][2]


def _march(vol, origins: np.ndarray, dirs: np.ndarray, t_max: float, step: float = 0.02) -> np.ndarray:
    """First distance at which each ray [N] meets a solid voxel, by small fixed steps (inf if none)."""
    ts = np.arange(0.0, t_max, step)
    pts = origins[:, None, :] + dirs[:, None, :] * ts[None, :, None]  # [N, T, 3]
    idx = np.floor((pts - vol.lower) / vol.res).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.array(vol.mat.shape)), axis=-1)
    solid = np.zeros(inside.shape, bool)
    solid[inside] = vol.mat[tuple(idx[inside].T)] != 0
    first = np.where(solid.any(axis=1), ts[np.argmax(solid, axis=1)], np.inf)
    return first


def test_projected_voxel_centres_land_on_pixels_whose_rays_reach_the_voxel_exactly_when_observed(tiny_bench):
    """Geometry round trip, independent of the generator's ray caster: project voxel centres with the
    stored `ego_to_pixel`, march the ray through that pixel in the scene, and compare with
    `mask_camera`: the ray enters the voxel before meeting a surface iff the voxel is observed."""
    ds = SynthDataset(tiny_bench["out"])
    f = ds.load("scene_0001", 1)
    town = scene_town([7, 1, _attempt(tiny_bench, "scene_0001")], "tiny")
    vol = town.volume_at(1 * get_preset("tiny").frame_dt)
    grid: EgoGrid = f.grid
    centres = grid.centers().reshape(-1, 3)
    half = np.asarray(grid.voxel_size) / 2
    rng = np.random.default_rng(0)
    checked = 0
    for k in range(f.num_uavs):
        E, K, cam_from_ego = f.ego_to_pixel[k, 0], f.intrinsics[k, 0], f.cam_from_ego[k, 0]
        H, W = f.images.shape[2:4]
        uv, z = G.project(E, centres)
        ui, vi = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        in_image = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
        obs = f.mask_camera[k].reshape(-1)
        assert not np.any(obs & ~in_image)  # nothing outside the image is observed
        pick = np.concatenate([rng.choice(np.flatnonzero(obs), 150, replace=False),
                               rng.choice(np.flatnonzero(in_image & ~obs), 150, replace=False)])
        ego_from_cam = G.invert_rigid(cam_from_ego)
        d_cam = np.stack([ui[pick], vi[pick], np.ones(len(pick))], -1) @ np.linalg.inv(K).T
        d_ego = (d_cam / np.linalg.norm(d_cam, axis=-1, keepdims=True)) @ ego_from_cam[:3, :3].T
        o_ego = ego_from_cam[:3, 3]
        # entry distance of each ray into its voxel's box (ego frame, slab test)
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (centres[pick] - half - o_ego) / d_ego
            tb = (centres[pick] + half - o_ego) / d_ego
        t_enter = np.minimum(ta, tb).max(-1)
        t_exit = np.maximum(ta, tb).min(-1)
        w_e = f.world_from_ego[k]
        hit = _march(vol, np.broadcast_to(G.transform_points(w_e, o_ego), d_ego.shape), d_ego @ w_e[:3, :3].T,
                     t_max=float(np.nanmax(np.where(np.isfinite(t_exit), t_exit, 0))) + 2.0)
        reaches = (t_exit >= t_enter) & (t_enter <= hit)
        clear = np.abs(t_enter - hit) > 0.05  # leave out rays that graze a surface at the voxel boundary
        observed_here = obs[pick]
        # an observed voxel is never behind a surface the marcher finds
        assert not np.any(clear & observed_here & ~reaches)
        # the marcher's fixed step can jump over a voxel corner that a ray clips (the DDA does not),
        # so it may rarely call a blocked ray clear; allow a few of those
        assert np.sum(clear & ~observed_here & reaches) <= 0.01 * clear.sum()
        assert clear.mean() > 0.9
        checked += int(clear.sum())
    assert checked > 1000


def test_five_camera_rig_and_png_images(tmp_path):
    res = generate(SynthConfig(out=str(tmp_path / "five"), scenes=1, frames=1, rig="five", image_format="png"),
                   progress=False)
    f = SynthDataset(res["out"])[0]
    assert f.num_uavs == 5 and f.camera_names == ("front", "left", "back", "right", "bottom")
    assert f.images.shape == (5, 5, 144, 256, 3)
    assert (Path(res["out"]) / "scenes/scene_0000/frame_000/uav_0/bottom.png").is_file()
    # five cameras see much more of the ego grid than one oblique camera
    assert f.mask_camera.mean() > 0.4


@pytest.mark.slow
def test_default_tiny_benchmark_size(tmp_path):
    res = generate(SynthConfig(out=str(tmp_path / "full"), workers=2), progress=False)
    assert res["uav_frames"] == 2000
    assert SynthDataset(res["out"], split="val").keys
