"""Pure geometry: rotations, camera mounts, projection, the ego grid."""

import numpy as np
import pytest

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.grid import EgoGrid


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.6), (np.pi / 2, 0.8), (np.pi, 1.0), (0.3, np.pi / 2)])
def test_camera_mount_is_a_right_handed_rotation_looking_down(yaw, pitch):
    R = G.camera_mount(yaw, pitch)
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    forward = R[:, 2]
    assert np.isclose(forward[2], -np.sin(pitch))  # tilted below the horizon by `pitch`
    assert np.isclose(R[2, 0], 0.0)  # image x (right) stays horizontal


def test_known_point_projects_to_the_principal_point_and_right_is_right():
    K = G.intrinsics(200, 100, np.deg2rad(90))
    pitch = np.deg2rad(45)
    world_from_body = G.rigid(G.body_attitude(0.0, 0.0, 0.0), np.array([0.0, 0.0, 50.0]))
    world_from_cam = world_from_body @ G.rigid(G.camera_mount(0.0, pitch), np.zeros(3))
    cam_from_ego = G.invert_rigid(world_from_cam) @ G.world_from_ego(np.zeros(3), 0.0)
    E = G.ego_to_pixel(K, cam_from_ego)
    uv, depth = G.project(E, np.array([[50.0, 0.0, 0.0], [50.0, -5.0, 0.0], [50.0, 0.0, 5.0]]))
    assert np.allclose(uv[0], [K[0, 2], K[1, 2]]) and np.isclose(depth[0], 50 * np.sqrt(2))
    assert uv[1, 0] > uv[0, 0]  # a point to the right (negative y) lands right of centre
    assert uv[2, 1] < uv[0, 1]  # a point above lands higher in the image


def test_invert_rigid_and_world_from_ego():
    T = G.world_from_ego(np.array([3.0, -4.0, 55.0]), 0.7)
    assert np.allclose(T @ G.invert_rigid(T), np.eye(4))
    assert np.allclose(G.transform_points(T, np.zeros(3)), [3.0, -4.0, 0.0])  # ground below the UAV
    assert np.allclose(G.transform_points(T, np.array([1.0, 0, 0])) - [3, -4, 0], [np.cos(0.7), np.sin(0.7), 0])


def test_pixel_rays_pass_through_pixel_centres():
    K = G.intrinsics(8, 6, 1.0)
    d = G.pixel_rays(K, 8, 6)
    uvw = d[2, 5] @ K.T
    assert np.allclose(uvw[:2] / uvw[2], [5, 2])


def test_ego_grid_centres_and_indices_round_trip():
    g = EgoGrid((64, 64, 16), (1.5625, 1.5625, 1.6))
    assert g.extent == (100.0, 100.0, 25.6)
    c = g.centers()
    assert c.shape == (64, 64, 16, 3)
    idx, inside = g.index_of(c)
    assert inside.all() and np.array_equal(idx[5, 7, 3], [5, 7, 3])
    _, inside = g.index_of(np.array([[50.01, 0, 1], [0, 0, -0.1], [0, -49.9, 25.5]]))
    assert inside.tolist() == [False, False, True]


@pytest.mark.parametrize("shape,size", [((64, 64), (1, 1, 1)), ((0, 4, 4), (1, 1, 1)), ((4, 4, 4), (1, 0, 1))])
def test_bad_grid_raises(shape, size):
    with pytest.raises(ValueError):
        EgoGrid(shape, size)
