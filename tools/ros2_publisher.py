"""A ROS 2 perception stack's stand-in: the simulated moving cylinders as
vision_msgs/msg/Detection3DArray on a ROS 2 graph that runs rmw_zenoh.

    python -m tools.ros2_publisher --scenario scenarios/env1.toml [--router tcp/127.0.0.1:7447]
        [--topic /detections] [--domain-id 0] [--distribution jazzy] [--seed N]
        [--frame-id map | --frame-id odom --frame-translation X,Y,Z --frame-yaw-deg DEG]
        [--truth-log PATH] [--duration S]

The same world and detector as tools.obstacle_publisher (mock_vehicle.world), published the
way a ROS 2 detector would: one Detection3DArray per batch of detections, each detection with
the obstacle's id, a hypothesis whose PoseWithCovariance carries the measured position and
its covariance, and the cylinder's box (2r x 2r x height). With --frame-id other than the
world's, positions are written in that frame (placed in the world by the translation and the
yaw given, which the daemon's ros2.frames must know). A node of its own on the graph
(this project's io/ros2). Writes the truth CSV for scoring; sends nothing native.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.contracts.events import kind, ready_line
from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.io.ros2 import codec
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.ros2.node import Ros2Node
from smpc_offboard.io.ros2.schema import Schema
from tools.obstacle_publisher import TRUTH_HEADER
from tools.procs import stop_on_signals

ROS2_PUBLISHER_EXIT = kind("ros2_publisher.exit", "exit t={elapsed_s:.1f}s arrays={arrays} detections={detections}")


def xyz(text: str) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in text.split(","))
    return x, y, z


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.ros2_publisher", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--router", default="tcp/127.0.0.1:7447", help="rmw_zenohd's endpoint")
    ap.add_argument("--topic", default="/detections")
    ap.add_argument("--domain-id", type=int, default=0)
    ap.add_argument("--distribution", default="jazzy")
    ap.add_argument("--node-name", default="perception_stand_in")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frame-id", default="map", help="the frame detections are written in")
    ap.add_argument("--frame-translation", type=xyz, default=(0.0, 0.0, 0.0), help="X,Y,Z: that frame in the world")
    ap.add_argument("--frame-yaw-deg", type=float, default=0.0, help="that frame's yaw in the world")
    ap.add_argument("--height", type=float, default=20.0, help="the cylinders' height in their boxes, m")
    ap.add_argument("--truth-log", type=Path)
    ap.add_argument("--duration", type=float, default=0.0, help="exit after S seconds (0: run)")
    return ap


class ArrayWriter:
    """Detections (world ENU) as one Detection3DArray in the chosen frame."""

    def __init__(self, sch: Schema, frame_id: str, translation: tuple[float, float, float], yaw_deg: float,
                 height_m: float) -> None:
        self.sch, self.frame_id, self.height = sch, frame_id, height_m
        yaw = math.radians(yaw_deg)
        self.r = codec.rotation_from_xyzw((0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
        self.t = np.asarray(translation, float)

    def message(self, stamp: float, dets: Sequence[tuple[str, float, np.ndarray, float, np.ndarray | None]]) -> Any:
        s, out = self.sch, []
        header = s.msg("std_msgs/msg/Header", stamp=codec.ros_time(s, stamp), frame_id=self.frame_id)
        for oid, t_det, pos_world, radius, cov_world in dets:
            p = self.r.T @ (np.array([pos_world[0], pos_world[1], 0.0]) - self.t)   # world -> frame
            cov6 = np.zeros((6, 6))
            if cov_world is not None:
                c3 = np.zeros((3, 3))
                c3[:2, :2] = cov_world
                cov6[:3, :3] = self.r.T @ c3 @ self.r
            pose = codec.ros_pose(s, p)
            hyp = s.msg("vision_msgs/msg/ObjectHypothesisWithPose",
                        hypothesis=s.msg("vision_msgs/msg/ObjectHypothesis", class_id="cylinder", score=1.0),
                        pose=s.msg("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=cov6.reshape(36)))
            box = s.msg("vision_msgs/msg/BoundingBox3D", center=pose,
                        size=s.msg("geometry_msgs/msg/Vector3", x=2 * radius, y=2 * radius, z=self.height))
            dh = s.msg("std_msgs/msg/Header", stamp=codec.ros_time(s, t_det), frame_id=self.frame_id)
            out.append(s.msg("vision_msgs/msg/Detection3D", header=dh, results=[hyp], bbox=box, id=oid))
        return s.msg(sm.DETECTION3D_ARRAY, header=header, detections=out)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    stop = stop_on_signals()
    cfg = Ros2Config(enabled=True, distribution=a.distribution, domain_id=a.domain_id, router=a.router,
                     node_name=a.node_name, connect_timeout_s=60.0)
    sch = Schema(a.distribution)
    node = Ros2Node(cfg, sch)
    try:
        node.open()
    except ConnectionError as e:
        print(f"ros2-publisher: {e}", file=sys.stderr)
        return 1
    pub = node.publisher(a.topic, sm.DETECTION3D_ARRAY)
    writer = ArrayWriter(sch, a.frame_id, a.frame_translation, a.frame_yaw_deg, a.height)
    wall0, mono0 = time.time(), time.monotonic()
    world = ObstacleWorld(sc.obstacles, a.seed, t0=0.0)
    detector = Detector(sc.detector, a.seed + 7919, t0=0.0)   # the obstacle publisher's seeds: the same world
    truth_fh = a.truth_log.open("w", newline="") if a.truth_log else None
    truth_w = csv.writer(truth_fh) if truth_fh else None
    if truth_w:
        truth_w.writerow(TRUTH_HEADER)
    print(ready_line("ros2-publisher", obstacles=len(sc.obstacles), topic=node.topic(a.topic), router=a.router,
                     frame=a.frame_id, key=pub.key), flush=True)
    n_arrays = n_det = 0
    last_truth = -1.0
    tick = 1.0 / max(sc.detector.rate_hz, 100.0)
    try:
        while not stop.is_set():
            t = time.monotonic() - mono0
            if a.duration and t >= a.duration:
                break
            world.advance(t)
            if detector.due(t):
                detector.measure(t, world)
            batch = [(d.obstacle_id, wall0 + d.stamp, d.position_enu_m, d.radius_m, d.covariance_m2)
                     for d in detector.release(t)]
            if batch:
                pub.put(sch.serialize(writer.message(wall0 + t, batch), sm.DETECTION3D_ARRAY))
                n_arrays, n_det = n_arrays + 1, n_det + len(batch)
            if truth_w and (any(ob.redrawn for ob in world.obs) or t - last_truth >= 0.05):
                for oid, pos, r, _vel in world.truth():
                    truth_w.writerow([f"{wall0 + t:.4f}", oid, f"{pos[0]:.4f}", f"{pos[1]:.4f}", f"{r:g}"])
                for ob in world.obs:
                    ob.redrawn = False
                last_truth = t
            time.sleep(max(0.0, tick - ((time.monotonic() - mono0) - t)))
    finally:
        if truth_fh:
            truth_fh.close()
        t = time.monotonic() - mono0
        print(ROS2_PUBLISHER_EXIT(wall0 + t, elapsed_s=t, arrays=n_arrays, detections=n_det).line(), flush=True)
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
