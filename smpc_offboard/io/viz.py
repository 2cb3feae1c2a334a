"""The flight as Foxglove sees it: well-known schemas built from the daemon's tick records.

`scene_messages(record)` turns one /smpc/tick record into Foxglove messages (protobuf,
foxglove-sdk): on `/scene` a `foxglove.SceneUpdate` with the vehicle, each obstacle as a
cylinder at its estimated mean with the 2-sigma ellipse of that mean, the planned path (N+1
points), the reference point and, when a simulation publishes them, the true obstacle
positions; on `/vehicle/pose` a `foxglove.PoseInFrame`; on `/plots` a JSON object with
solve and step time, clearance (estimated and true) and slack. The flight log writes them
beside its JSON channels; `LiveView` serves them over Foxglove's WebSocket protocol from
its own thread and queue, so the control tick never waits on a viewer.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

FRAME = "world"  # world ENU, the frame of every record
SCENE_TOPIC, POSE_TOPIC, PLOTS_TOPIC = "/scene", "/vehicle/pose", "/plots"
OBSTACLE_HEIGHT_M = 20.0


def _schemas() -> dict[str, Any]:
    from foxglove.messages import PoseInFrame, SceneUpdate

    return {SCENE_TOPIC: SceneUpdate.get_schema(), POSE_TOPIC: PoseInFrame.get_schema()}


def schemas() -> dict[str, tuple[str, str, bytes]]:
    """topic -> (schema name, schema encoding, schema data) of the protobuf channels."""
    return {t: (s.name, s.encoding, bytes(s.data)) for t, s in _schemas().items()}


def _ellipse_points(mean: np.ndarray, cov: np.ndarray, z: float, n: int = 36) -> list[Any]:
    from foxglove.messages import Point3

    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    axes = v * (2.0 * np.sqrt(np.maximum(w, 0.0)))  # 2-sigma semi-axes as columns
    ang = np.linspace(0.0, 2.0 * math.pi, n + 1)
    pts = mean[None, :] + np.cos(ang)[:, None] * axes[:, 0] + np.sin(ang)[:, None] * axes[:, 1]
    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in pts]


def scene_messages(rec: dict[str, Any]) -> list[tuple[str, bytes | dict[str, Any]]]:
    """(topic, payload) for one tick record: protobuf bytes on the scene and pose topics,
    a dict on the JSON plots topic."""
    from foxglove.messages import (
        Color,
        CubePrimitive,
        CylinderPrimitive,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        PoseInFrame,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        Timestamp,
        Vector3,
    )

    t = float(rec["t"])
    ts = Timestamp(sec=int(t), nsec=int((t - int(t)) * 1e9))
    st = rec["state"]
    pos = [float(v) for v in st["pos"]]
    q = [float(v) for v in st["q"]]  # (w, x, y, z) ENU/FLU
    quat = Quaternion(x=q[1], y=q[2], z=q[3], w=q[0])
    level = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    vehicle_pose = Pose(position=Vector3(x=pos[0], y=pos[1], z=pos[2]), orientation=quat)
    ents = [SceneEntity(timestamp=ts, frame_id=FRAME, id="vehicle", cubes=[CubePrimitive(
        pose=vehicle_pose, size=Vector3(x=0.6, y=0.6, z=0.15), color=Color(r=0.1, g=0.4, b=1.0, a=1.0))])]
    z_draw = pos[2]
    plots: dict[str, Any] = {"t": t}
    for tr in rec.get("tracks", []):
        mean = np.asarray(tr["mean"], float)
        cov = np.asarray(tr["cov"], float)
        r = float(tr["r"])
        ents.append(SceneEntity(
            timestamp=ts, frame_id=FRAME, id=f"obstacle/{tr['id']}",
            cylinders=[CylinderPrimitive(
                pose=Pose(position=Vector3(x=float(mean[0]), y=float(mean[1]), z=OBSTACLE_HEIGHT_M / 2),
                          orientation=level),
                size=Vector3(x=2 * r, y=2 * r, z=OBSTACLE_HEIGHT_M), color=Color(r=0.9, g=0.3, b=0.2, a=0.35))],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.08, scale_invariant=False,
                                 points=_ellipse_points(mean, cov, z_draw), color=Color(r=1.0, g=0.6, b=0.0, a=1.0))]))
        plots[f"clearance_est_m/{tr['id']}"] = round(float(tr["clearance"]), 4)
    for tr in rec.get("truth", []):
        p = tr["pos"]
        r = float(tr["r"])
        ents.append(SceneEntity(
            timestamp=ts, frame_id=FRAME, id=f"truth/{tr['id']}",
            cylinders=[CylinderPrimitive(
                pose=Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=OBSTACLE_HEIGHT_M / 2), orientation=level),
                size=Vector3(x=2 * r, y=2 * r, z=OBSTACLE_HEIGHT_M), color=Color(r=0.5, g=0.5, b=0.5, a=0.25))]))
        plots[f"clearance_true_m/{tr['id']}"] = round(math.hypot(pos[0] - p[0], pos[1] - p[1]) - r, 4)
    plan = rec.get("plan")
    if plan is not None and len(plan):
        ents.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="plan", lines=[LinePrimitive(
            type=LinePrimitiveLineType.LineStrip, thickness=0.1, scale_invariant=False,
            points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in plan],
            color=Color(r=0.2, g=0.9, b=0.3, a=1.0))]))
    d = rec.get("diag")
    if d is not None:
        ref = d["ref"]
        ents.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="reference", spheres=[SpherePrimitive(
            pose=Pose(position=Vector3(x=float(ref[0]), y=float(ref[1]), z=float(ref[2])), orientation=level),
            size=Vector3(x=0.4, y=0.4, z=0.4), color=Color(r=1.0, g=1.0, b=1.0, a=0.9))]))
        plots.update({"solve_ms": d["solve_ms"], "step_ms": d["step_ms"], "obstacle_slack": d["slack"],
                      "soft_slack": d["soft"], "fallback": d["fallback"] != "none"})
    if "setpoint" in rec:
        plots["thrust"] = rec["setpoint"]["thrust"]
    scene = SceneUpdate(entities=ents)
    pose = PoseInFrame(timestamp=ts, frame_id=FRAME, pose=vehicle_pose)
    return [(SCENE_TOPIC, scene.encode()), (POSE_TOPIC, pose.encode()), (PLOTS_TOPIC, plots)]


class LiveView:
    """Foxglove's WebSocket protocol on HOST:PORT (loopback by default), fed from a queue by
    its own thread at `rate_hz`: `offer(record)` never blocks the caller."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 10.0) -> None:
        self.host, self.port, self.rate_hz = host, port, rate_hz
        self.q: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=4)
        self.dropped = 0
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._last_t = -math.inf

    def start(self) -> None:
        import foxglove

        self._ctx = foxglove.Context()
        self._server = foxglove.start_server(name="smpc-offboard", host=self.host, port=self.port, context=self._ctx)
        self.port = int(self._server.port)
        self._chans: dict[str, Any] = {t: foxglove.Channel(t, schema=s, message_encoding="protobuf", context=self._ctx)
                                       for t, s in _schemas().items()}
        self._chans[PLOTS_TOPIC] = foxglove.Channel(PLOTS_TOPIC, message_encoding="json", context=self._ctx)
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    def due(self, t: float) -> bool:
        """Whether a record at t would be shown (so that the caller builds none in between)."""
        return t - self._last_t >= 1.0 / self.rate_hz - 1e-6

    def offer(self, rec: dict[str, Any]) -> None:
        t = float(rec["t"])
        if not self.due(t):
            return
        self._last_t = t
        try:
            self.q.put_nowait(rec)
        except queue.Full:
            self.dropped += 1  # a slow viewer loses frames, never the control loop

    def _run(self) -> None:
        while True:
            rec = self.q.get()
            if rec is None:
                return
            try:
                ns = int(float(rec["t"]) * 1e9)
                for topic, payload in scene_messages(rec):
                    self._chans[topic].log(payload, log_time=ns)
            except Exception as e:  # a bad frame must not stop the viewer
                log.warning("foxglove live view: %s", e)

    def stop(self) -> None:
        if self._thread is not None:
            self.q.put(None)
            self._thread.join(2.0)
        if self._server is not None:
            self._server.stop()
