"""Against a ROS 2 client the project did not write: zenoh-ros2-sdk (PyPI), its own RIHS01
hashing, keys, attachment and liveliness tokens, talking to the daemon through a router while
the daemon flies the mock.

The client publishes vision_msgs/msg/Detection3DArray (the scenario's obstacles, at 20 Hz) as
a perception stack would; it finds the daemon's node and topics with their types as `ros2
topic list -t` / `ros2 topic info -v` do; it receives the daemon's nav_msgs/msg/Path at >= 9 Hz.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.io.ros2.schema import Schema
from tests.ros2_msgs import msg_files
from tools.loopback import LoopbackFlight
from tools.procs import REPO_ROOT

pytestmark = pytest.mark.loopback
SCENARIO = "scenarios/short.toml"


def _sdk(msgs: Path) -> Any:
    import zenoh_ros2_sdk as sdk

    sdk.get_registry(str(msgs))   # the registry is the SDK's singleton: the first call's directory holds
    assert Path(sdk.get_registry().messages_dir) == msgs, "the SDK's registry was made elsewhere first"
    return sdk


def test_an_independent_ros2_client_feeds_the_flying_daemon_and_gets_its_path(tmp_path: Path) -> None:
    msg_files(Schema("jazzy"), tmp_path / "msgs")
    sdk = _sdk(tmp_path / "msgs")
    sc = load_scenario(REPO_ROOT / SCENARIO)
    with LoopbackFlight(tmp_path / "flight", SCENARIO, seed=3, ros2=True, start_publisher=False) as flight:
        port = flight.ports.ros2_router
        paths: list[tuple[float, Any]] = []
        sub = sdk.ROS2Subscriber("/smpc/path", "nav_msgs/msg/Path", lambda m: paths.append((time.monotonic(), m)),
                                 node_name="sdk_listener", router_port=port, domain_id=0)
        pub = sdk.ROS2Publisher("/detections", "vision_msgs/msg/Detection3DArray", node_name="sdk_detector",
                                router_port=port, domain_id=0)
        T = pub.session_mgr.store.types   # the SDK's own message classes
        stop, sent = threading.Event(), [0]

        def detections() -> None:
            while not stop.wait(0.05):
                now = time.time()
                stamp = T["builtin_interfaces/msg/Time"](sec=int(now), nanosec=int((now % 1) * 1e9))
                header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="map")
                dets = []
                for ob in sc.obstacles:
                    pose = T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=ob.center_enu_m[0], y=ob.center_enu_m[1], z=0.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
                    cov = np.zeros(36)
                    cov[0] = cov[7] = 0.04
                    hyp = T["vision_msgs/msg/ObjectHypothesisWithPose"](
                        hypothesis=T["vision_msgs/msg/ObjectHypothesis"](class_id="cylinder", score=0.9),
                        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov))
                    size = T["geometry_msgs/msg/Vector3"](x=2 * ob.radius_m, y=2 * ob.radius_m, z=20.0)
                    dets.append(T["vision_msgs/msg/Detection3D"](
                        header=header, results=[hyp], bbox=T["vision_msgs/msg/BoundingBox3D"](center=pose, size=size),
                        id=ob.id))
                pub.publish(header=header, detections=dets)
                sent[0] += 1

        th = threading.Thread(target=detections, daemon=True)
        th.start()
        try:
            assert flight.daemon is not None
            flight.daemon.wait_event("goal", 120.0)
            t_goal = time.monotonic()
            stop.set()
            th.join(5.0)
            # as `ros2 topic list -t` sees the graph
            topics = dict(sdk.get_topic_names_and_types(domain_id=0, router_port=port, timeout=2.0))
            want = {"/smpc/path": ["nav_msgs/msg/Path"], "/smpc/pose": ["geometry_msgs/msg/PoseStamped"],
                    "/smpc/tracks": ["vision_msgs/msg/Detection3DArray"],
                    "/smpc/markers": ["visualization_msgs/msg/MarkerArray"],
                    "/diagnostics": ["diagnostic_msgs/msg/DiagnosticArray"],
                    "/detections": ["vision_msgs/msg/Detection3DArray"]}
            assert {k: topics.get(k) for k in want} == want, topics
            info = sdk.get_topic_info("/smpc/path", domain_id=0, router_port=port, timeout=2.0, verbose=True)
            assert [(p.node_name, p.node_namespace) for p in info.publishers] == [("smpc_offboard", "/")]
            det_info = sdk.get_topic_info("/detections", domain_id=0, router_port=port, timeout=2.0, verbose=True)
            assert {s.node_name for s in det_info.subscribers} == {"smpc_offboard"}
            assert flight.wait_daemon_exit(90.0) == 0
        finally:
            stop.set()
            sub.close()
            pub.close()
            sdk.ZenohSession.get_instance().close()
    (bridge,) = [e.fields for e in flight.daemon.events("ros2_summary")]
    assert bridge["received"] == sent[0] > 100 and bridge["rejected_messages"] == 0     # every array heard, used
    assert bridge["accepted"] == bridge["detections"] == sent[0] * len(sc.obstacles)
    flying = [(t, m) for t, m in paths if t <= t_goal]   # from the first plan to the goal
    assert len(flying) >= 50
    t0, t1 = flying[0][0], flying[-1][0]
    assert (len(flying) - 1) / (t1 - t0) >= 9.0, f"{len(flying)} paths in {t1 - t0:.2f} s"
    assert {len(m.poses) for _, m in flying} == {31}   # stages 0..N of the 30-step horizon
    assert {m.header.frame_id for _, m in flying} == {"map"}
    assert flight.summary() is not None and flight.summary().fields["goal_reached"]   # type: ignore[union-attr]
