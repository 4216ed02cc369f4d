"""Where the errors lie (models/error_structure.py), against hand-computed grids."""

import itertools

import numpy as np

from mcop_edge.models.error_structure import ErrorStructure, camera_centres, distance_to, in_front_of
from mcop_edge.runtime.classes import FREE
from mcop_edge.runtime.geometry import rigid
from mcop_edge.runtime.grid import EgoGrid

BUILDING, VEHICLE = 2, 4


def test_distance_to_is_the_chebyshev_distance_to_the_nearest_true_voxel():
    rng = np.random.default_rng(0)
    mask = rng.random((7, 6, 5)) < 0.04
    d = distance_to(mask, limit=3)
    true = np.argwhere(mask)
    for v in itertools.product(range(7), range(6), range(5)):
        nearest = np.abs(true - np.array(v)).max(1).min()
        assert d[v] == min(nearest, 4), v  # limit + 1 beyond the limit
    assert (distance_to(np.zeros((3, 3, 3), bool), limit=2) == 3).all()  # a class that is not there


def test_in_front_of_finds_a_true_voxel_behind_on_the_camera_ray():
    grid = EgoGrid((20, 10, 4), (1.0, 1.0, 1.0))  # x −10..10, y −5..5, z 0..4
    target = np.zeros(grid.shape, bool)
    target[14, 5, 1] = True  # centre (4.5, 0.5, 1.5)
    camera = np.array([-10.5, 0.5, 1.5])  # on the line y = 0.5, z = 1.5
    voxels = np.array([[11, 5, 1],  # 3 voxels in front of it, on its ray
                       [8, 5, 1],   # 6 in front
                       [3, 5, 1],   # 11 in front: beyond the reach of 7
                       [11, 8, 1],  # in front, but off the ray
                       [16, 5, 1],  # behind it
                       [13, 5, 1]])  # just in front
    assert in_front_of(voxels, target, camera, grid).tolist() == [True, True, False, False, False, True]
    assert in_front_of(np.zeros((0, 3), int), target, camera, grid).shape == (0,)


def test_error_structure_counts_by_hand():
    grid = EgoGrid((20, 10, 4), (1.0, 1.0, 1.0))
    gt = np.full(grid.shape, FREE, np.uint8)
    gt[14:16, 4:6, 0:2] = BUILDING  # a 2 × 2 × 2 building, 8 voxels
    gt[2, 2, 0] = VEHICLE
    pred = gt.copy()
    pred[13, 4:6, 0:2] = BUILDING  # 4 false positives one voxel in front of the facade, on the rays
    pred[14:16, 4:6, 2] = BUILDING  # 4 on the roof: within 1 voxel, not in front along a ray
    pred[2, 8, 3] = BUILDING  # 1 far away
    pred[15, 5, 1] = FREE  # one building voxel missed
    pred[2, 2, 0] = FREE  # the vehicle missed ...
    pred[9, 2, 0] = VEHICLE  # ... and seen 7 voxels away
    mask = np.ones(grid.shape, bool)
    mask[2, 8, 3] = False  # a false positive outside the mask is not counted
    e = ErrorStructure(depth=4)
    e.update(pred, gt, mask, np.array([[-10.5, 0.5, 1.0]]), grid)
    s = e.summary()
    b = s["building"]
    assert b["false_positives"] == 8
    assert (b["within_1"], b["within_3"], b["within_7"]) == (1.0, 1.0, 1.0)
    assert b["in_front_on_ray"] == 0.5  # the 4 in front of the facade
    # per height: z 0: 6 predicted, 4 true, 4 both; z 1: 5, 4, 3 (one missed); z 2: 4, 0, 0; z 3: none
    assert b["precision_per_height"] == [round(4 / 6, 4), 0.6, 0.0, None]
    assert b["recall_per_height"] == [1.0, 0.75, None, None]
    v = s["vehicle"]
    assert v["false_positives"] == 1 and (v["within_1"], v["within_3"], v["within_7"]) == (0.0, 0.0, 1.0)
    assert v["recall_per_height"][0] == 0.0 and v["in_front_on_ray"] == 0.0
    assert s["road"]["false_positives"] == 0 and s["road"]["within_1"] is None


def test_camera_centres_are_the_swarms_cameras_in_the_egos_frame():
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90° about z
    world_from_ego = np.stack([rigid(np.eye(3), np.array([10.0, 0.0, 0.0])),  # ego 0 at x = 10, facing east
                               rigid(quarter, np.array([0.0, 5.0, 0.0]))])  # ego 1 at y = 5, facing north
    cam_from_ego = np.stack([[rigid(np.eye(3), np.array([0.0, 0.0, -50.0]))],  # camera 50 m above its ego
                             [rigid(np.eye(3), np.array([-2.0, 0.0, -40.0]))]])  # 2 m ahead, 40 m up
    # UAV 1's camera: world (0, 5, 0) + its heading north · 2 m + 40 m up = (0, 7, 40); from ego 0: (−10, 7, 40)
    np.testing.assert_allclose(camera_centres(cam_from_ego, world_from_ego, 0, [0, 1]),
                               [[0.0, 0.0, 50.0], [-10.0, 7.0, 40.0]], atol=1e-12)
    np.testing.assert_allclose(camera_centres(cam_from_ego, world_from_ego, 1, [1]), [[2.0, 0.0, 40.0]], atol=1e-12)
