"""The pure parts under the real readers, by hand: resampling labels between grids, the swarm mask
carried across ego frames, label maps, quaternions and attitudes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcop_edge.models.data.descriptor import LabelMap
from mcop_edge.models.data.occ3d import swarm_mask
from mcop_edge.models.data.reader import DatasetError
from mcop_edge.models.data.resample import resample_labels
from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.classes import BUILDING, FREE, GROUND, VEHICLE
from mcop_edge.runtime.grid import EgoGrid

from .formats import quaternion


def test_resampling_takes_the_most_frequent_occupied_class_and_any_mask():
    src, dst = EgoGrid((4, 4, 4), (1.0, 1.0, 1.0)), EgoGrid((2, 2, 2), (2.0, 2.0, 2.0))
    sem = np.full(src.shape, FREE, np.uint8)
    sem[0:2, 0:2, 0:2] = GROUND
    sem[0, 0, 0] = VEHICLE  # 1 vehicle against 7 ground
    sem[2, 2, 2] = BUILDING  # alone among free: occupied wins over free
    sem[0, 2, 0], sem[1, 2, 0] = VEHICLE, BUILDING  # a tie goes to the lower id
    mask = np.zeros(src.shape, bool)
    mask[3, 3, 3] = True
    out, masks = resample_labels(sem, {"mask_camera": mask}, src, dst)
    assert out[0, 0, 0] == GROUND and out[1, 1, 1] == BUILDING and out[0, 1, 0] == BUILDING
    assert out[1, 0, 0] == FREE and out[0, 0, 1] == FREE
    assert masks["mask_camera"].sum() == 1 and masks["mask_camera"][1, 1, 1]
    # onto a finer grid, every cell copies the one it lies in; outside the source is free
    fine, _ = resample_labels(out, {}, dst, EgoGrid((8, 8, 4), (0.5, 0.5, 1.0)))
    assert fine[0, 0, 0] == GROUND and fine[3, 3, 1] == GROUND and fine[4, 4, 2] == BUILDING
    with pytest.raises(ValueError, match="source grid"):
        resample_labels(sem[:2], {}, src, dst)


def test_the_swarm_mask_is_the_union_of_what_each_uav_observes_where_the_grids_overlap():
    grid = EgoGrid((10, 10, 2), (1.0, 1.0, 1.0))
    w_e = np.stack([G.world_from_ego(np.zeros(3), 0.0), G.world_from_ego(np.array([3.0, 0.0, 0.0]), np.pi)])
    cam = np.zeros((2,) + grid.shape, bool)
    cam[1, 5, 5, 0] = True  # UAV 1's cell (5, 5): ego x, y in [0, 1) → world x in (2, 3], y in (-1, 0]
    out = swarm_mask(cam, w_e, grid)
    assert out[1].sum() == 1 and out[1, 5, 5, 0]
    assert out[0].sum() == 1 and out[0, 7, 4, 0]  # world (2.5, -0.5) in UAV 0's grid: x index 7, y index 4
    cam[0, 0, 0, 0] = True  # outside UAV 1's grid (world x -4.5): UAV 1 gains nothing
    assert swarm_mask(cam, w_e, grid)[1].sum() == 1


def test_a_label_map_maps_every_id_or_says_which_are_missing():
    m = LabelMap.parse({"3": "building", "17": "free", "4": "vehicle"}, Path("map.json"))
    assert m.apply(np.array([3, 17, 4], np.uint8), Path("a.npz")).tolist() == [BUILDING, FREE, VEHICLE]
    with pytest.raises(DatasetError, match=r"a.npz: class ids \[5\] are not in map.json"):
        m.apply(np.array([3, 5]), Path("a.npz"))
    with pytest.raises(DatasetError, match="not a class id"):
        LabelMap.parse({"x": "free"}, Path("map.json"))
    with pytest.raises(DatasetError, match=r"a.npz: class ids \[7\] are not in our seven classes"):
        LabelMap.identity().apply(np.array([6, 7]), Path("a.npz"))


def test_quaternions_and_attitudes_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)
        R = G.body_attitude(yaw, pitch, roll)
        np.testing.assert_allclose(G.rotation_from_quaternion(quaternion(R)), R, atol=1e-12)
        np.testing.assert_allclose(G.attitude_of(R), (yaw, pitch, roll), atol=1e-9)
    assert np.allclose(G.rotation_from_quaternion([2.0, 0, 0, 0]), np.eye(3))  # normalised
    with pytest.raises(ValueError, match="not a rotation"):
        G.rotation_from_quaternion([0, 0, 0, 0])
    down = G.rigid(G.body_attitude(0.7, 0, 0) @ G.camera_mount(0.0, np.pi / 2), np.zeros(3))
    assert G.camera_heading(down) == pytest.approx(0.7)  # looking straight down: the image's top faces ahead
    oblique = G.rigid(G.body_attitude(-2.0, 0, 0) @ G.camera_mount(0.5, 0.8), np.zeros(3))
    assert G.camera_heading(oblique) == pytest.approx(-1.5)
