"""The pose history: interpolation at an image's time, staleness, and the boot-time clock."""

import numpy as np
import pytest

from mcop_edge.runtime import geometry as G
from mcop_edge.runtime.pose_buffer import BootClock, PoseBuffer, PoseUnavailable


def test_interpolates_position_linearly_and_attitude_by_slerp():
    buf = PoseBuffer(hold_s=0.1)
    for t, yaw in ((10.0, 0.0), (10.1, 0.4)):
        buf.add_attitude(t, G.body_attitude(yaw, 0.1, 0.0))
    buf.add_position(10.0, np.array([0.0, 0.0, 50.0]))
    buf.add_position(10.2, np.array([2.0, -4.0, 52.0]))
    p = buf.pose_at(10.05)
    assert np.allclose(p.position, [0.5, -1.0, 50.5])
    assert np.allclose(p.rotation, G.body_attitude(0.2, 0.1, 0.0), atol=1e-9) and np.isclose(p.yaw, 0.2)
    assert p.time_us == 10_050_000
    held = buf.pose_at(10.19)  # attitude held (within hold_s), position still interpolated
    assert np.isclose(held.yaw, 0.4) and np.allclose(held.position, [1.9, -3.8, 51.9])
    with pytest.raises(PoseUnavailable, match="newest attitude is .* older"):
        buf.pose_at(10.5)
    with pytest.raises(PoseUnavailable, match="before the oldest"):
        buf.pose_at(9.0)
    assert buf.latest_time() == 10.1


def test_heading_takes_the_short_way_across_plus_minus_180_degrees():
    buf = PoseBuffer()
    buf.add_attitude(0.0, G.body_attitude(np.pi - 0.1, 0.0, 0.0))  # heading 174°
    buf.add_attitude(1.0, G.body_attitude(-np.pi + 0.1, 0.0, 0.0))  # heading −174°: 11.5° further, not 348° back
    buf.add_position(0.0, np.zeros(3))
    buf.add_position(1.0, np.zeros(3))
    for f, want in ((0.25, np.pi - 0.05), (0.5, np.pi), (0.75, -np.pi + 0.05)):
        yaw = buf.pose_at(f).yaw
        assert abs(np.angle(np.exp(1j * (yaw - want)))) < 1e-9, (f, yaw, want)


def test_rates_come_from_the_sample_timestamps():
    buf = PoseBuffer()
    assert buf.rates_hz() == {"attitude": None, "position": None}
    for i in range(101):  # 25 Hz attitude over 4 s, 5 Hz position
        buf.add_attitude(i / 25, np.eye(3))
        if i % 5 == 0:
            buf.add_position(i / 25, np.zeros(3))
    rates = buf.rates_hz()
    assert np.isclose(rates["attitude"], 25.0) and np.isclose(rates["position"], 5.0)


def test_a_4_hz_autopilot_keeps_a_pose_until_it_is_stale():
    """Regression: the newest sample was refused 0.2 s after it came, though the pose is stale only
    after `hold_s` (1 s): a 4 Hz autopilot made /readyz answer 503 on a fifth of its polls."""
    buf = PoseBuffer()
    for i in range(5):  # samples every 0.25 s, the newest at 1.00 s
        buf.add_attitude(i * 0.25, G.body_attitude(0.1 * i, 0.0, 0.0))
        buf.add_position(i * 0.25, np.array([float(i), 0.0, 50.0]))
    held = buf.pose_at(1.21)
    assert np.allclose(held.position, [4.0, 0.0, 50.0]) and np.isclose(held.yaw, 0.4)  # the newest, held
    assert buf.pose_at(1.99).position[0] == 4.0
    with pytest.raises(PoseUnavailable, match="held for at most 1.0 s"):
        buf.pose_at(2.01)


def test_empty_buffer_and_horizon():
    buf = PoseBuffer(horizon_s=1.0)
    with pytest.raises(PoseUnavailable, match="no attitude"):
        buf.pose_at(0.0)
    for i in range(50):
        buf.add_attitude(i * 0.1, np.eye(3))
        buf.add_position(i * 0.1, np.zeros(3))
    with pytest.raises(PoseUnavailable, match="before the oldest"):
        buf.pose_at(2.5)  # dropped: older than the 1 s horizon (and than the 1 s hold)
    assert buf.pose_at(4.5).time_us == 4_500_000


def test_boot_clock_takes_the_least_delayed_offset_and_survives_a_reboot():
    clock = BootClock()
    assert clock.to_local(1000, 101.05) == pytest.approx(101.05)  # offset 100.05 so far
    assert clock.to_local(1100, 101.11) == pytest.approx(101.11)  # offset 100.01: less delay
    assert clock.to_local(1200, 101.30) == pytest.approx(101.21)  # a late message keeps the best offset
    assert clock.to_local(50, 205.0) == pytest.approx(205.0)  # boot time went back: the autopilot rebooted
