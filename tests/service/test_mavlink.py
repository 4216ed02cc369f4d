"""MAVLink 2 over UDP loopback: `mcop-edge sim-autopilot` as a real process feeding the pose source."""

import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from mcop_edge.runtime.pose_buffer import PoseUnavailable
from mcop_edge.service.mavlink_pose import MavlinkConfig, MavlinkPoseSource
from mcop_edge.service.sim_autopilot import Trajectory

ORIGIN = (47.397742, 8.545594, 488.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sim(port: int, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mcop_edge.service.cli", "sim-autopilot", "--connect",
                             f"udpout:127.0.0.1:{port}", "--origin", ",".join(map(str, ORIGIN)), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(predicate, timeout: float = 10.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


def has_pose(source: MavlinkPoseSource) -> bool:
    try:
        source.pose_at()
        return True
    except PoseUnavailable:
        return False


@pytest.mark.parametrize("use_origin", [True, False])
def test_pose_follows_the_simulated_orbit_and_link_loss_is_detected(use_origin):
    port = free_udp_port()
    source = MavlinkPoseSource(MavlinkConfig(f"udpin:127.0.0.1:{port}", origin=ORIGIN if use_origin else None,
                                             rate_hz=25.0, link_timeout_s=2.5, stale_s=0.5)).start()
    sim = start_sim(port, "--trajectory", "orbit", "--radius", "30", "--speed", "6", "--altitude", "55",
                    "--center", "10,-5", "--rate", "5")
    try:
        wait_for(lambda: has_pose(source))
        time.sleep(2.0)
        status = source.status()
        assert status["link"] and status["position_source"] == ("GLOBAL_POSITION_INT" if use_origin
                                                                else "LOCAL_POSITION_NED")
        rate = source.buffer.rates_hz()["attitude"]  # from the messages' own timestamps, not a local sleep
        assert 18 < rate < 32, f"asked for 25 Hz with SET_MESSAGE_INTERVAL, got {rate:.1f} ATTITUDE/s (default 5 Hz)"
        traj = Trajectory(kind="orbit", center=(10.0, -5.0), altitude=55.0, radius=30.0, speed=6.0)
        offset = source.boot_offset_s()  # local time − autopilot boot time
        for dt in (0.3, 0.15, 0.05):
            t = time.time() - dt
            pose = source.buffer.pose_at(t)
            expect, yaw = traj.state(t - offset)
            assert np.linalg.norm(pose.position - expect) < 0.3, (pose.position, expect)
            assert abs(np.angle(np.exp(1j * (pose.yaw - yaw)))) < 0.03
            assert abs(pose.altitude - 55.0) < 0.05
        sim.terminate()
        sim.wait(timeout=10)
        wait_for(lambda: not source.status()["link"], timeout=8.0)
        with pytest.raises(PoseUnavailable, match="link lost"):
            source.pose_at()
    finally:
        sim.kill()
        source.close()



def test_a_4_hz_autopilot_keeps_the_daemon_ready():
    """Regression: the newest pose was refused 0.2 s after it came, so with an autopilot streaming at
    4 Hz a fifth of the polls found no pose, though the pose is stale only after `stale_s` (1 s)."""
    port = free_udp_port()
    source = MavlinkPoseSource(MavlinkConfig(f"udpin:127.0.0.1:{port}", origin=ORIGIN, rate_hz=4.0,
                                             stale_s=1.0)).start()
    sim = start_sim(port, "--trajectory", "hover", "--altitude", "55", "--rate", "4")
    try:
        wait_for(lambda: has_pose(source))
        polls = []
        for _ in range(60):  # 3 s of polls, every 50 ms: all phases of the 250 ms sample period
            polls.append(has_pose(source))
            time.sleep(0.05)
        assert all(polls), f"{polls.count(False)} of {len(polls)} polls found no pose"
        assert 2.0 < source.status()["messages"]["ATTITUDE"] / 4.0 < 8.0  # it did stream at about 4 Hz
    finally:
        sim.kill()
        source.close()
