"""Autopilot pose → project frames: MAVLink NED/FRD conventions, geodetic tangent plane, gimbals,
and known world points landing where expected in each camera and each UAV's grid."""

import numpy as np
import pytest

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime import pose as P
from mcop_edge.runtime.grid import EgoGrid

W, H = 256, 128
K = G.intrinsics(W, H, np.radians(90))


@pytest.mark.parametrize("yaw,pitch,roll", [(0.3, 0.2, -0.1), (-2.5, -0.4, 0.25), (1.5, 0.0, 0.0)])
def test_mavlink_attitude_equals_project_body_attitude(yaw, pitch, roll):
    # project convention: ENU yaw from east, pitch nose down +, roll right wing down +
    # MAVLink ATTITUDE: NED yaw from north clockwise, pitch nose up +, roll right wing down +
    pose = P.pose_from_mavlink(roll, -pitch, np.pi / 2 - yaw, north=20.0, east=10.0, down=-50.0)
    assert np.allclose(pose.rotation, G.body_attitude(yaw, pitch, roll), atol=1e-12)
    assert np.allclose(pose.position, [10.0, 20.0, 50.0]) and pose.altitude == 50.0
    assert np.isclose(pose.yaw, yaw)
    w, x, y, z = (np.cos(0.6), 0.0, 0.0, np.sin(0.6))  # yaw 1.2 rad clockwise from north
    q_pose = P.pose_from_mavlink(0, 0, 0, 0, 0, 0, q=(w, x, y, z))
    assert np.allclose(q_pose.rotation, P.pose_from_mavlink(0, 0, 1.2, 0, 0, 0).rotation)


def test_known_ground_points_land_where_expected_in_the_camera():
    pose = P.pose_from_mavlink(0.0, 0.0, np.pi / 2 - np.radians(30), 20.0, 10.0, -50.0)  # ENU yaw 30°
    down = P.Camera.fixed(K, pitch_down=np.pi / 2)
    oblique = P.Camera.fixed(K, pitch_down=np.pi / 4)
    e2p = P.rig_ego_to_pixel(pose, [down, oblique]).astype(np.float64)
    heading = np.array([np.cos(np.radians(30)), np.sin(np.radians(30)), 0.0])
    ego_from_world = G.invert_rigid(pose.world_from_ego())
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    below = G.transform_points(ego_from_world, np.array([10.0, 20.0, 0.0]))
    ahead = G.transform_points(ego_from_world, np.array([10.0, 20.0, 0.0]) + 50.0 * heading)
    uv, depth = G.project(e2p[0], below)
    assert np.allclose(uv, centre) and np.isclose(depth, 50.0)
    uv, depth = G.project(e2p[1], ahead)  # 45° down, 50 m up → the optical axis meets the ground 50 m ahead
    assert np.allclose(uv, centre) and np.isclose(depth, 50.0 * np.sqrt(2))
    left = G.transform_points(ego_from_world, np.array([10.0, 20.0, 0.0]) + 50.0 * heading
                              + 5.0 * np.array([-heading[1], heading[0], 0.0]))
    uv, _ = G.project(e2p[1], left)
    assert uv[0] < centre[0] and np.isclose(uv[1], centre[1], atol=1.0)  # to the left in the image


def test_a_world_point_lands_in_the_expected_cell_of_each_uav_grid():
    grid = EgoGrid((64, 64, 16), (1.5625, 1.5625, 1.6))
    point = np.array([10.0, 30.0, 1.0])  # world ENU
    facing_north = P.pose_from_mavlink(0, 0, 0.0, 20.0, 10.0, -50.0)  # at (10, 20), NED yaw 0 = north
    facing_east = P.pose_from_mavlink(0, 0, np.pi / 2, 30.0, 0.0, -50.0)  # at (0, 30), heading east
    for pose, expect_xy in ((facing_north, (10.0, 0.0)), (facing_east, (10.0, 0.0))):
        ego = G.transform_points(G.invert_rigid(pose.world_from_ego()), point)
        assert np.allclose(ego[:2], expect_xy) and np.isclose(ego[2], 1.0)
        idx, inside = grid.index_of(ego)
        assert inside and tuple(idx) == (38, 32, 0)


def test_geodetic_tangent_plane():
    origin = (47.397742, 8.545594, 488.0)
    assert np.allclose(P.geodetic_to_enu(*origin, origin), 0.0, atol=1e-6)
    north = P.geodetic_to_enu(origin[0] + 0.001, origin[1], origin[2], origin)
    east = P.geodetic_to_enu(origin[0], origin[1] + 0.001, origin[2] + 10.0, origin)
    assert abs(north[0]) < 1e-3 and 111.0 < north[1] < 111.4  # one millidegree of latitude ≈ 111.2 m
    assert 75.0 < east[0] < 75.6 and abs(east[1]) < 0.01 and np.isclose(east[2], 10.0, atol=1e-3)
    for enu in ([0.0, 0.0, 0.0], [120.0, -80.0, 55.0], [-3000.0, 2500.0, 300.0]):
        back = P.geodetic_to_enu(*P.enu_to_geodetic(np.array(enu), origin), origin)
        assert np.allclose(back, enu, atol=1e-3)


def test_gimbal_frames():
    vehicle = P.pose_from_mavlink(0.05, 0.02, 1.0, 0, 0, -50.0)  # slightly tilted, heading 1 rad from north
    q_down45 = (np.cos(-np.pi / 8), 0.0, np.sin(-np.pi / 8), 0.0)  # FRD pitch −45°: looking 45° down
    in_vehicle = P.gimbal_body_from_camera(q_down45, P.GIMBAL_YAW_IN_VEHICLE_FRAME, vehicle)
    world_axis = vehicle.rotation @ in_vehicle[:3, :3] @ np.array([0.0, 0.0, 1.0])  # optical axis in ENU
    heading = np.array([np.sin(1.0), np.cos(1.0)])  # NED yaw 1 rad → ENU (east, north)
    assert np.isclose(world_axis[2], -np.sin(np.pi / 4))  # stabilised: 45° below the horizon despite the tilt
    assert np.allclose(world_axis[:2] / np.linalg.norm(world_axis[:2]), heading)
    q_earth = (np.cos(0.5), 0.0, 0.0, np.sin(0.5))  # level, yaw 1 rad from north in the earth frame
    in_earth = P.gimbal_body_from_camera(q_earth, P.GIMBAL_YAW_IN_EARTH_FRAME, vehicle)
    axis = vehicle.rotation @ in_earth[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert np.allclose(axis, [np.sin(1.0), np.cos(1.0), 0.0])
    level = P.pose_from_mavlink(0, 0, 0.3, 0, 0, -50.0)
    fixed = P.Camera.fixed(K, pitch_down=np.pi / 4).body_from_camera
    assert np.allclose(P.gimbal_body_from_camera(q_down45, P.GIMBAL_YAW_IN_VEHICLE_FRAME, level), fixed)
