"""A loopback flight from ROS 2 detections alone (what `tools.demo --ros2` flies): the router,
the mock, the daemon with its bridge, and tools.ros2_publisher writing its detections in a
frame of its own (`odom`, turned 45 degrees and moved), which the daemon places in the world
by its ros2.frames. The short scenario: goal reached, no collision step, every array heard."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tools.loopback import LoopbackFlight

pytestmark = pytest.mark.loopback


def test_flown_from_ros2_detections_in_another_frame(tmp_path: Path) -> None:
    yaw = math.radians(45.0)
    q = f"[0.0, 0.0, {math.sin(yaw / 2):.12f}, {math.cos(yaw / 2):.12f}]"
    frames = f'ros2.frames=[{{frame_id = "odom", translation_m = [5.0, -3.0, 0.0], rotation_xyzw = {q}}}]'
    with LoopbackFlight(tmp_path, "scenarios/short.toml", seed=4, ros2=True, daemon_args=["--set", frames],
                        publisher_args=["--frame-id", "odom", "--frame-translation", "5,-3,0",
                                        "--frame-yaw-deg", "45"]) as flight:
        assert flight.wait_daemon_exit(180.0) == 0
        assert flight.publisher is not None
        flight.publisher.stop()
        (sent,) = [e.fields for e in flight.publisher.events("ros2_publisher.exit")]
    (bridge,) = [e.fields for e in flight.daemon.events("ros2_summary")]  # type: ignore[union-attr]
    # the default bridge (on threads of the daemon's): every decoded detection tracked
    assert bridge["rejected_messages"] == 0 and bridge["accepted"] == bridge["detections"] > 100, bridge
    assert bridge["received"] <= sent["arrays"]       # the publisher ran on after the daemon closed
    s = flight.score()
    assert s.goal_reached and s.collisions == 0, s.as_dict()
