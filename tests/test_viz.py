"""The flight in Foxglove: the scene built from a tick record (decoded with Foxglove's own
protobuf classes), the flight log's Foxglove channels, and the live view over WebSocket."""

from __future__ import annotations

import json
import signal
import struct
import time
from pathlib import Path

import numpy as np
import pytest
import websockets.sync.client as ws_client
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

from smpc_offboard.io import viz
from smpc_offboard.io.flightlog import FlightLog
from tests.flight import LoopbackFlight
from tools.procs import free_tcp_port

COV = np.array([[0.5, 0.2], [0.2, 0.3]])


def _record(t: float = 100.0) -> dict[str, object]:
    plan = np.column_stack([np.linspace(0, 3, 31), np.zeros(31), np.full(31, 5.0)])
    return {
        "t": t, "phase": "flying", "age_s": 0.01,
        "state": {"pos": np.array([1.0, 2.0, 5.0]), "vel": np.zeros(3), "q": np.array([1.0, 0, 0, 0]),
                  "armed": True, "mode": "OFFBOARD"},
        "setpoint": {"q": np.array([1.0, 0, 0, 0]), "thrust_n": 14.7, "thrust": 0.5},
        "plan": plan,
        "diag": {"status": "solved", "ok": True, "iter": 3, "solve_ms": 0.02, "step_ms": 0.5, "fallback": "none",
                 "rows": 0, "slack": 0.0, "soft": 0.0, "progress": 1.0, "ref": np.array([1.5, 2.0, 5.0]),
                 "integral": np.zeros(3)},
        "tracks": [{"id": "o1", "r": 2.0, "mean": np.array([10.0, 0.5]), "cov": COV, "clearance": 5.0}],
        "truth": [{"id": "o1", "pos": (10.4, 0.1), "r": 2.0}],
    }


def test_scene_has_vehicle_obstacles_ellipse_plan_reference_and_truth() -> None:
    out = dict(viz.scene_messages(_record()))
    scene = SceneUpdate()
    scene.ParseFromString(out[viz.SCENE_TOPIC])
    ents = {e.id: e for e in scene.entities}
    assert set(ents) == {"vehicle", "obstacle/o1", "truth/o1", "plan", "reference"}
    v = ents["vehicle"].cubes[0].pose.position
    assert (v.x, v.y, v.z) == (1.0, 2.0, 5.0)
    cyl = ents["obstacle/o1"].cylinders[0]
    assert (cyl.pose.position.x, cyl.pose.position.y) == (10.0, 0.5) and cyl.size.x == 4.0
    # the ellipse: every point at Mahalanobis distance 2 from the mean
    pts = np.array([[p.x, p.y] for p in ents["obstacle/o1"].lines[0].points]) - [10.0, 0.5]
    m2 = np.einsum("ij,jk,ik->i", pts, np.linalg.inv(COV), pts)
    np.testing.assert_allclose(m2, 4.0, rtol=1e-9)
    assert len(ents["plan"].lines[0].points) == 31
    assert ents["truth/o1"].cylinders[0].pose.position.x == 10.4
    pose = PoseInFrame()
    pose.ParseFromString(out[viz.POSE_TOPIC])
    assert pose.frame_id == "world" and pose.pose.position.z == 5.0
    plots = out[viz.PLOTS_TOPIC]
    assert isinstance(plots, dict)
    assert plots["clearance_true_m/o1"] == pytest.approx(np.hypot(1 - 10.4, 2 - 0.1) - 2.0, abs=1e-4)


def test_flight_log_carries_foxglove_channels(tmp_path: Path) -> None:
    log = FlightLog(tmp_path / "f.mcap", scene_hz=10.0)
    log.start()
    for i in range(50):  # 1 s of ticks at 50 Hz
        log.write("/smpc/tick", 100.0 + 0.02 * i, _record(100.0 + 0.02 * i))
    log.close()
    counts: dict[str, int] = {}
    with (tmp_path / "f.mcap").open("rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == viz.SCENE_TOPIC:
                assert schema is not None and schema.name == "foxglove.SceneUpdate" and schema.encoding == "protobuf"
                SceneUpdate().ParseFromString(msg.data)
            if channel.topic == viz.PLOTS_TOPIC:
                assert "solve_ms" in json.loads(msg.data)
    assert counts["/smpc/tick"] == 50
    assert counts[viz.SCENE_TOPIC] == counts[viz.POSE_TOPIC] == counts[viz.PLOTS_TOPIC] == 10


@pytest.mark.loopback
def test_live_view_streams_the_flight(tmp_path: Path) -> None:
    """The daemon with --foxglove: a WebSocket client subscribes and receives scene updates
    at 10-20 Hz carrying the vehicle's position as it climbs."""
    port = free_tcp_port()
    with LoopbackFlight(tmp_path, daemon_args=["--foxglove", f"127.0.0.1:{port}"]) as f:
        f.daemon.wait_event("foxglove", 20.0)  # type: ignore[union-attr]
        with ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],  # type: ignore[arg-type]
                               open_timeout=10) as ws:
            chans: dict[str, int] = {}
            deadline = time.monotonic() + 10.0
            while len(chans) < 3 and time.monotonic() < deadline:
                m = json.loads(ws.recv(timeout=5))
                if m["op"] == "advertise":
                    chans.update({c["topic"]: c["id"] for c in m["channels"]})
            assert {viz.SCENE_TOPIC, viz.POSE_TOPIC, viz.PLOTS_TOPIC} <= set(chans)
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": chans[viz.SCENE_TOPIC]}, {"id": 2, "channelId": chans[viz.POSE_TOPIC]}]}))
            z: list[float] = []
            stamps: list[float] = []
            deadline = time.monotonic() + 40.0
            while time.monotonic() < deadline and (not z or max(z) < 3.0):
                m = ws.recv(timeout=10)
                if not isinstance(m, bytes):
                    continue
                op, sub = struct.unpack_from("<BI", m)
                if op != 1 or sub != 1:
                    continue
                scene = SceneUpdate()
                scene.ParseFromString(m[13:])
                veh = [e for e in scene.entities if e.id == "vehicle"]
                assert len(veh) == 1
                z.append(veh[0].cubes[0].pose.position.z)
                stamps.append(time.monotonic())
        f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        code = f.wait_daemon_exit(15.0)
    assert code == 0
    assert max(z) >= 3.0, "the scene never showed the vehicle climbing"
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 8.0 <= rate <= 22.0, rate
