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
    # through the bridge's own process (the default): every decoded detection refused by the
    # checks, tracked, refused by the tracker, pushed out while the daemon was busy, or still
    # waiting at the close
    counts = {k: bridge.get(k) for k in ("detections", "accepted", "late", "overflow", "pending", "forwarded",
                                         "checks_rejected", "failures", "rejected_messages")}
    assert bridge["rejected_messages"] == 0 and bridge["detections"] > 100, counts
    assert sum(bridge["checks_rejected"].values()) + bridge["accepted"] + bridge["late"] + bridge["overflow"] \
        + bridge["pending"] == bridge["detections"], counts
    # (CI's clean clones pushed 385-480 of about 1,000 out while the receive thread compiled the
    # tracker's kernels for the writable arrays pickle gave back, docs/ros2.md; the contracts
    # now unpickle through their constructors, and all but a few get through)
    assert bridge["accepted"] >= 0.95 * bridge["detections"], counts
    assert bridge["received"] <= sent["arrays"]       # the publisher ran on after the daemon closed
    s = flight.score()
    assert s.goal_reached and s.collisions == 0, s.as_dict()
