"""ROS 2 messages <-> the project's types, in the world's ENU frame (REP 103: ENU world, FLU body).

In: a vision_msgs/msg/Detection3DArray becomes one Detection per detection (id, the best
hypothesis' position and covariance, or the box's centre without one; the box's footprint as
a cylinder's radius), a geometry_msgs/msg/PoseWithCovarianceStamped one Detection of a
configured obstacle; each placed in the world by its header's frame (FrameMap). What fails
here is a `Rejected` with a cause; what parses goes on to the feed's own checks (wire).
Out: the plan as nav_msgs/msg/Path, the vehicle as geometry_msgs/msg/PoseStamped, the tracks
as vision_msgs/msg/Detection3DArray and visualization_msgs/msg/MarkerArray, a status as
diagnostic_msgs/msg/DiagnosticArray. Every message is built and serialized by rosbags.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from smpc_offboard.contracts.types import Detection
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.config import FrameTransform
from smpc_offboard.io.ros2.schema import Schema

Track = tuple[str, float, np.ndarray, np.ndarray]   # id, radius m, mean (2,) m, covariance (2, 2) m^2


class Rejected(ValueError):
    """A message, or one detection in it, that cannot be used; `cause` names why (counted)."""

    CAUSES = ("cdr", "frame", "id", "stamp", "non_finite", "radius")

    def __init__(self, cause: str, detail: str) -> None:
        assert cause in self.CAUSES, cause
        self.cause = cause
        super().__init__(f"{cause}: {detail}")


def rotation_from_xyzw(q: Sequence[float]) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class FrameMap:
    """frame_id -> (R, t) placing that frame in the world; the world frame is the identity."""

    def __init__(self, world_frame: str, transforms: Sequence[FrameTransform] = ()) -> None:
        self.world_frame = world_frame
        self._map: dict[str, tuple[np.ndarray, np.ndarray] | None] = {world_frame: None}
        for f in transforms:
            self._map[f.frame_id] = (rotation_from_xyzw(f.rotation_xyzw), np.asarray(f.translation_m, float))

    def place(self, frame_id: str, point: Any, pose_cov: np.ndarray | None) -> tuple[Any, Any]:
        """A geometry_msgs Point and its pose's 6x6 row-major covariance (or None) as a position
        and a 2x2 covariance in the world's x, y. An all-zero position covariance is "unknown"
        (ROS's convention): None, left to the tracker's own measurement noise."""
        if frame_id not in self._map:
            raise Rejected("frame", f"unknown frame_id {frame_id[:40]!r} (ros2.world_frame, ros2.frames)")
        rt = self._map[frame_id]
        if rt is None:   # the world frame: the x, y parts as they are (the common case, kept cheap)
            cov = None
            if pose_cov is not None:
                cxx, cxy, cyx, cyy = (pose_cov.item(i) for i in (0, 1, 6, 7))
                cov = [[cxx, cxy], [cyx, cyy]] if (cxx or cxy or cyx or cyy) else None
            return (point.x, point.y), cov
        r, t = rt
        world = r @ np.array([point.x, point.y, point.z], float) + t
        c3 = None if pose_cov is None else np.asarray(pose_cov, float).reshape(6, 6)[:3, :3]
        return world[:2], None if c3 is None or not c3.any() else (r @ c3 @ r.T)[:2, :2]


def stamp_s(t: Any) -> float:
    return float(t.sec) + 1e-9 * float(t.nanosec)


def footprint_radius_m(size: Any, footprint: str) -> float:
    """A box's footprint as a cylinder: the circle round it, or the circle in it."""
    sx, sy = float(size.x), float(size.y)
    r = 0.5 * math.hypot(sx, sy) if footprint == "circumscribed" else 0.5 * min(sx, sy)
    if not (math.isfinite(r) and r > 0 and sx > 0 and sy > 0):
        raise Rejected("radius", f"box size {sx:g} x {sy:g} m")
    return r


def _detection(oid: str, stamp: float, point: Any, pose_cov: np.ndarray | None, frame: str,
               radius_m: float, frames: FrameMap) -> Detection:
    if not oid:
        raise Rejected("id", "empty id (a tracker's id is what the daemon tracks)")
    if stamp <= 0:
        raise Rejected("stamp", "the header's stamp is zero")
    xy, cov = frames.place(frame, point, pose_cov)
    try:
        return Detection(oid, stamp, xy, radius_m, cov)
    except ValueError as e:   # non-finite numbers: the types refuse them
        raise Rejected("non_finite", str(e)) from None


def detections_from_array(sch: Schema, payload: bytes, frames: FrameMap, footprint: str,
                          id_prefix: str = "") -> list[Detection | Rejected]:
    """Every detection of a Detection3DArray, or why it was refused; Rejected('cdr') raised
    for a payload that is no Detection3DArray."""
    try:
        msg = sch.deserialize(payload, sm.DETECTION3D_ARRAY)
    except Exception as e:  # rosbags' SerdeError, struct.error, IndexError, UnicodeDecodeError...
        raise Rejected("cdr", f"{type(e).__name__}: {str(e)[:80]}") from None
    out: list[Detection | Rejected] = []
    for d in msg.detections:
        try:
            frame = d.header.frame_id or msg.header.frame_id
            stamp = stamp_s(d.header.stamp) or stamp_s(msg.header.stamp)
            radius = footprint_radius_m(d.bbox.size, footprint)
            if d.results:
                best = d.results[0] if len(d.results) == 1 else max(d.results, key=lambda h: h.hypothesis.score)
                pos, cov = best.pose.pose.position, best.pose.covariance
            else:
                pos, cov = d.bbox.center.position, None
            out.append(_detection(id_prefix + d.id if d.id else "", stamp, pos, cov, frame, radius, frames))
        except Rejected as r:
            out.append(r)
    return out


def detection_from_pose(sch: Schema, payload: bytes, frames: FrameMap, obstacle_id: str,
                        radius_m: float) -> Detection:
    """A PoseWithCovarianceStamped as one configured obstacle's detection (or Rejected)."""
    try:
        msg = sch.deserialize(payload, sm.POSE_COV_STAMPED)
    except Exception as e:
        raise Rejected("cdr", f"{type(e).__name__}: {str(e)[:80]}") from None
    return _detection(obstacle_id, stamp_s(msg.header.stamp), msg.pose.pose.position, msg.pose.covariance,
                      msg.header.frame_id, radius_m, frames)


# --- out ------------------------------------------------------------------------------------------
def ros_time(sch: Schema, t_s: float) -> Any:
    sec = math.floor(t_s)
    return sch.msg("builtin_interfaces/msg/Time", sec=int(sec), nanosec=min(int(round((t_s - sec) * 1e9)), 999_999_999))


def ros_header(sch: Schema, t_s: float, frame: str) -> Any:
    return sch.msg("std_msgs/msg/Header", stamp=ros_time(sch, t_s), frame_id=frame)


def ros_pose(sch: Schema, xyz: Sequence[float] | np.ndarray,
          q_wxyz: Sequence[float] | np.ndarray = (1.0, 0.0, 0.0, 0.0)) -> Any:
    w, x, y, z = (float(c) for c in q_wxyz)
    return sch.msg("geometry_msgs/msg/Pose",
                   position=sch.msg("geometry_msgs/msg/Point", x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                   orientation=sch.msg("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w))


def path_message(sch: Schema, t_s: float, frame: str, times_s: Sequence[float] | np.ndarray,
                 positions_enu_m: np.ndarray) -> Any:
    """The plan: stage k at t + times_s[k] (k = 0..N, stage 0 the vehicle now), positions in the
    world, no orientation."""
    poses = [sch.msg(sm.POSE_STAMPED, header=ros_header(sch, t_s + float(tk), frame), pose=ros_pose(sch, p))
             for tk, p in zip(times_s, np.asarray(positions_enu_m, float), strict=True)]
    return sch.msg(sm.PATH, header=ros_header(sch, t_s, frame), poses=poses)


def pose_message(sch: Schema, t_s: float, frame: str, pos_enu_m: Sequence[float] | np.ndarray,
                 q_enu_flu: Sequence[float] | np.ndarray) -> Any:
    """The vehicle: position in the world, attitude of its FLU body in ENU (w, x, y, z in)."""
    return sch.msg(sm.POSE_STAMPED, header=ros_header(sch, t_s, frame), pose=ros_pose(sch, pos_enu_m, q_enu_flu))


def _pose_cov(cov_m2: np.ndarray) -> np.ndarray:
    c = np.zeros((6, 6))
    c[:2, :2] = cov_m2
    return c.reshape(36)


def tracks_message(sch: Schema, t_s: float, frame: str, tracks: Sequence[Track], height_m: float) -> Any:
    """The tracked obstacles: each a detection whose hypothesis carries mean and covariance,
    its box the cylinder's (2r x 2r x height, standing on the ground)."""
    header = ros_header(sch, t_s, frame)
    dets = []
    for oid, r, mean, cov in tracks:
        centre = ros_pose(sch, (mean[0], mean[1], 0.5 * height_m))
        hyp = sch.msg("vision_msgs/msg/ObjectHypothesisWithPose",
                      hypothesis=sch.msg("vision_msgs/msg/ObjectHypothesis", class_id="obstacle", score=1.0),
                      pose=sch.msg("geometry_msgs/msg/PoseWithCovariance", pose=centre, covariance=_pose_cov(cov)))
        box = sch.msg("vision_msgs/msg/BoundingBox3D", center=centre,
                      size=sch.msg("geometry_msgs/msg/Vector3", x=2.0 * r, y=2.0 * r, z=height_m))
        dets.append(sch.msg("vision_msgs/msg/Detection3D", header=header, results=[hyp], bbox=box, id=oid))
    return sch.msg(sm.DETECTION3D_ARRAY, header=header, detections=dets)


def _ellipse(cov_m2: np.ndarray, k: float = 2.0) -> tuple[float, float, float]:
    """The k-sigma ellipse of a 2x2 covariance: diameters along its axes and the first axis' yaw."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_m2, float))
    a, b = (2.0 * k * math.sqrt(max(v, 0.0)) for v in vals[::-1])
    return max(a, 0.01), max(b, 0.01), math.atan2(vecs[1, 1], vecs[0, 1])


def markers_message(sch: Schema, t_s: float, frame: str, tracks: Sequence[Track], height_m: float) -> Any:
    """For RViz: DELETEALL, then per track its cylinder and its 2-sigma ellipse on the ground."""
    header = ros_header(sch, t_s, frame)

    def marker(ns: str, i: int, action: int, **kw: Any) -> Any:
        return sch.blank("visualization_msgs/msg/Marker", header=header, ns=ns, id=i, action=action, **kw)

    def colour(r: float, g: float, b: float, a: float) -> Any:
        return sch.msg("std_msgs/msg/ColorRGBA", r=r, g=g, b=b, a=a)

    out = [marker("", 0, 3)]   # DELETEALL: a track that went is no longer drawn
    for i, (_, r, mean, cov) in enumerate(tracks):
        out.append(marker("obstacles", i, 0, type=3, pose=ros_pose(sch, (mean[0], mean[1], 0.5 * height_m)),
                          scale=sch.msg("geometry_msgs/msg/Vector3", x=2.0 * r, y=2.0 * r, z=height_m),
                          color=colour(0.9, 0.2, 0.2, 0.5)))
        a, b, yaw = _ellipse(cov)
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        out.append(marker("covariance", i, 0, type=3, pose=ros_pose(sch, (mean[0], mean[1], 0.05), q),
                          scale=sch.msg("geometry_msgs/msg/Vector3", x=a, y=b, z=0.1),
                          color=colour(1.0, 0.8, 0.1, 0.6)))
    return sch.msg(sm.MARKER_ARRAY, markers=out)


LEVELS = {"ok": 0, "warn": 1, "error": 2, "stale": 3}


def diagnostics_message(sch: Schema, t_s: float, name: str, hardware_id: str, level: str, text: str,
                        values: dict[str, Any]) -> Any:
    status = sch.msg("diagnostic_msgs/msg/DiagnosticStatus", level=LEVELS[level], name=name, message=text,
                     hardware_id=hardware_id,
                     values=[sch.msg("diagnostic_msgs/msg/KeyValue", key=k, value=str(v)) for k, v in values.items()])
    return sch.msg(sm.DIAGNOSTIC_ARRAY, header=ros_header(sch, t_s, ""), status=[status])
