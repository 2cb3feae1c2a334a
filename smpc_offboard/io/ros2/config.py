"""The ROS 2 bridge's configuration: the [ros2] table of the daemon's TOML.

What a user of rmw_zenoh sets: the domain id, the router's endpoint, the node's name, the
topics, the frames their detections come in and the ROS 2 distribution whose type hashes
the keys carry. Plain dataclasses: importing this needs neither rosbags nor zenoh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from smpc_offboard.contracts.tomlconf import ConfigError, spec

# The distributions whose message definitions the typestore has (rosbags' stores); Humble's
# rmw_zenoh puts no type hash in its keys (ROS 2 has type hashes from Iron on)
DISTRIBUTIONS = ("humble", "jazzy", "kilted", "lyrical")


@dataclass(frozen=True)
class FrameTransform:
    """Where a frame sits in the world (ENU): p_world = R(rotation) p_frame + translation."""

    frame_id: str = spec(nonempty=True, doc="a header's frame_id, as the perception stack writes it")
    translation_m: tuple[float, float, float] = spec((0.0, 0.0, 0.0), doc="the frame's origin in the world, m")
    rotation_xyzw: tuple[float, float, float, float] = spec(
        (0.0, 0.0, 0.0, 1.0), doc="the frame's orientation in the world, a unit quaternion in ROS's order (x, y, z, w)")

    def __post_init__(self) -> None:
        n = math.sqrt(sum(c * c for c in self.rotation_xyzw))
        if not 0.99 < n < 1.01:
            raise ConfigError([("rotation_xyzw", f"not a unit quaternion (norm {n:.4f})")])


@dataclass(frozen=True)
class PoseInput:
    """One obstacle from a geometry_msgs/msg/PoseWithCovarianceStamped topic (no size in it)."""

    topic: str = spec(nonempty=True, doc="the obstacle's pose topic")
    obstacle_id: str = spec(nonempty=True, doc="the id the daemon tracks it under")
    radius_m: float = spec(gt=0.0, doc="its radius, m (a pose carries none)")


@dataclass(frozen=True)
class Ros2Config:
    enabled: bool = spec(False, doc="join a ROS 2 graph that runs rmw_zenoh (needs the `ros2` extra: rosbags, xxhash)")
    distribution: Literal["humble", "jazzy", "kilted", "lyrical"] = spec(
        "jazzy", doc="the ROS 2 distribution of the graph: its message definitions and RIHS01 type hashes "
                     "(humble: keys carry TypeHashNotSupported, GIDs are 24 bytes)")
    domain_id: int = spec(0, ge=0, le=232, doc="ROS_DOMAIN_ID")
    router: str = spec("tcp/127.0.0.1:7447", nonempty=True,
                       doc="the endpoint of rmw_zenohd (the bridge is a Zenoh client of it)")
    config_file: str = spec("", doc="a zenoh JSON5 config for the bridge's session (TLS, access control); "
                                    "replaces `router`")
    connect_timeout_s: float = spec(10.0, gt=0.0, doc="wait this long for the router at start")
    node_name: str = spec("smpc_offboard", nonempty=True, doc="the node `ros2 node list` shows")
    namespace: str = spec("/", nonempty=True, doc="the node's namespace; relative topic names go under it")
    world_frame: str = spec("map", nonempty=True, doc="the world's frame_id (ENU, REP 103): outputs are in it, "
                                                      "and detections in it need no transform")
    frames: tuple[FrameTransform, ...] = spec((), doc="other frames detections may come in, placed in the world "
                                                      "(an unknown frame_id is rejected and counted)")
    detections_topic: str = spec("/detections", doc="vision_msgs/msg/Detection3DArray in; empty: none")
    pose_inputs: tuple[PoseInput, ...] = spec(
        (), doc="geometry_msgs/msg/PoseWithCovarianceStamped in, one obstacle each")
    footprint: Literal["circumscribed", "inscribed"] = spec(
        "circumscribed", doc="a box's footprint as a cylinder: the circle round the box (covers it), or the "
                             "circle in it (exact for a cylinder's box)")
    isolation: Literal["process", "thread"] = spec(
        "process", doc="where the bridge decodes and publishes: a child process of its own (the control tick "
                       "keeps the interpreter), or a thread of the daemon's (one process less)")
    queue_depth: int = spec(32, ge=1, le=100_000, doc="messages kept per ROS 2 publisher while the bridge decodes "
                                                     "(publishers are served in turn); older ones are shed, counted")
    id_prefix: str = spec("", doc="put before every ROS 2 detection's id (keeps them apart from native ids)")
    path_topic: str = spec("smpc/path", doc="nav_msgs/msg/Path out: the planned path; empty: off")
    pose_topic: str = spec("smpc/pose", doc="geometry_msgs/msg/PoseStamped out: the vehicle (ENU/FLU); empty: off")
    tracks_topic: str = spec("smpc/tracks", doc="vision_msgs/msg/Detection3DArray out: the tracked obstacles with "
                                                "covariance; empty: off")
    markers_topic: str = spec("smpc/markers", doc="visualization_msgs/msg/MarkerArray out: the tracks for RViz; "
                                                  "empty: off")
    status_topic: str = spec("/diagnostics", doc="diagnostic_msgs/msg/DiagnosticArray out; empty: off")
    publish_hz: float = spec(10.0, gt=0.0, le=50.0, doc="the outputs' rate")
    obstacle_height_m: float = spec(20.0, gt=0.0, doc="the tracked cylinders' height in the outputs (boxes, markers)")

    def __post_init__(self) -> None:
        names = [f.frame_id for f in self.frames]
        probs = [("frames", f"frame_id {n!r} twice") for n in {n for n in names if names.count(n) > 1}]
        if self.world_frame in names:
            probs.append(("frames", f"{self.world_frame!r} is the world frame (world_frame): no transform"))
        ids = [p.obstacle_id for p in self.pose_inputs]
        probs += [("pose_inputs", f"obstacle_id {i!r} twice") for i in {i for i in ids if ids.count(i) > 1}]
        for key in ("namespace",):
            if not getattr(self, key).startswith("/"):
                probs.append((key, "must start with /"))
        if probs:
            raise ConfigError(probs)
