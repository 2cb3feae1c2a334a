"""The ROS 2 bridge on a real Zenoh graph: a router child (tools.ros2_router, rmw_zenohd's
stand-in), the bridge as its client, other clients publishing and observing.

- the node and its endpoints are visible as liveliness tokens (what `ros2 node list` and
  `ros2 topic list` read); detections go through the obstacle feed into the tracker; the
  plan goes out as nav_msgs/msg/Path at 10 Hz with rmw_zenoh's attachment;
- 10,000 fuzzed payloads (seeded), published with CongestionControl.BLOCK so none is lost on
  the way: every one is received, refused and counted, none reaches the tracker.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
import zenoh

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import VehiclePlan, VehicleState
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.ros2 import codec, graph
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.bridge import Ros2Bridge
from smpc_offboard.io.ros2.config import PoseInput, Ros2Config
from smpc_offboard.io.ros2.schema import Schema
from smpc_offboard.io.zenoh_feed import ObstacleFeed, make_config
from tools.procs import wait_until
from tools.ros2_bench import arrays
from tools.ros2_publisher import ArrayWriter

pytestmark = pytest.mark.loopback
BOX = ((-60.0, -60.0, 0.0), (60.0, 60.0, 30.0))


def _bridge(router: str, **kw: Any) -> tuple[Ros2Bridge, ObstacleFeed]:
    feed = ObstacleFeed(None, ObstacleTracker(TrackerConfig()), box=BOX)  # type: ignore[arg-type]  # handle() only
    st = VehicleState(time.time(), [1.0, 2.0, 10.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    b = Ros2Bridge(Ros2Config(enabled=True, router=router, footprint="inscribed", **kw), feed,
                   vehicle_state=lambda: (st, 0.01))
    b.open()
    return b, feed


def _client(router: str) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[router], connect_timeout_s=10.0))


def _tokens(s: zenoh.Session) -> list[str]:
    return [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]


def test_the_bridge_on_the_graph(router: str) -> None:
    bridge, feed = _bridge(router, pose_inputs=(PoseInput("/lead/pose", "lead", 0.6),))
    sch = bridge.schema
    obs = _client(router)
    try:
        zid = str(bridge.node.session.info.zid())  # type: ignore[union-attr]
        det, path = sch.types[sm.DETECTION3D_ARRAY], sch.types[sm.PATH]
        want = {f"@ros2_lv/0/{zid}/0/0/NN/%/%/smpc_offboard",
                f"@ros2_lv/0/{zid}/0/1/MS/%/%/smpc_offboard/%detections/{det.dds_name}/{det.type_hash}/2::,10:,:,:,,",
                f"@ros2_lv/0/{zid}/0/3/MP/%/%/smpc_offboard/%smpc%path/{path.dds_name}/{path.type_hash}/::,10:,:,:,,"}
        wait_until(lambda: want <= set(_tokens(obs)), 10.0, "the node's, its subscription's and the Path's tokens")
        assert len([t for t in _tokens(obs) if f"/{zid}/" in t]) == 1 + 2 + 5   # node, two inputs, five outputs

        got: list[tuple[float, Any, tuple[int, int, bytes]]] = []
        sub = obs.declare_subscriber(graph.data_key(0, "/smpc/path", path.dds_name, path.type_hash),
                                     lambda s: got.append((time.monotonic(), sch.deserialize(
                                         s.payload.to_bytes(), sm.PATH), graph.decode_attachment(
                                         s.attachment.to_bytes()))))
        pub = obs.declare_publisher(graph.data_key(0, "/detections", det.dds_name, det.type_hash))
        now = time.time()
        w = ArrayWriter(sch, "map", (0.0, 0.0, 0.0), 0.0, 20.0)
        pub.put(sch.serialize(w.message(now, [("o1", now, np.array([5.0, 5.0]), 2.0, np.eye(2) * 0.1),
                                              ("o2", now, np.array([-5.0, 5.0]), 3.0, None)]), sm.DETECTION3D_ARRAY),
                attachment=graph.encode_attachment(1, int(now * 1e9), bytes(16)))
        wait_until(lambda: bridge.stats.accepted == 2, 10.0, "both detections in the tracker")
        assert feed.track_count() == 2 and feed.stats.accepted == 2
        pc = sch.types[sm.POSE_COV_STAMPED]
        lead = sch.msg(sm.POSE_COV_STAMPED, header=codec.ros_header(sch, time.time(), "map"),
                       pose=sch.msg("geometry_msgs/msg/PoseWithCovariance", pose=codec.ros_pose(sch, (3.0, 1.0, 0.0)),
                                    covariance=np.eye(6).reshape(36) * 0.05))
        obs.put(graph.data_key(0, "/lead/pose", pc.dds_name, pc.type_hash), sch.serialize(lead, sm.POSE_COV_STAMPED),
                attachment=graph.encode_attachment(1, time.time_ns(), bytes(16)))
        wait_until(lambda: feed.track_count() == 3, 10.0, "the pose input's obstacle tracked")
        wrong = obs.declare_publisher(graph.data_key(0, "/detections", path.dds_name, path.type_hash))
        wrong.put(b"\x00\x01\x00\x00")
        wait_until(lambda: bridge.stats.rejected["type"] == 1, 10.0, "another type on the topic, counted")

        others: dict[str, Any] = {}
        subs = [obs.declare_subscriber(graph.data_key(0, topic, sch.types[typ].dds_name, sch.types[typ].type_hash),
                                       lambda s, typ=typ: others.__setitem__(typ, sch.deserialize(
                                           s.payload.to_bytes(), typ)))
                for topic, typ in (("/smpc/pose", sm.POSE_STAMPED), ("/smpc/tracks", sm.DETECTION3D_ARRAY),
                                   ("/diagnostics", sm.DIAGNOSTIC_ARRAY))]
        plan = np.column_stack([np.arange(31.0), np.zeros(31), np.full(31, 10.0)])
        now = time.time()
        bridge.offer("state", wire.encode_vehicle_state(now, [1.0, 2.0, 10.0], [0.0, 0.0, 0.0], "OFFBOARD", True))
        bridge.offer("tracks", wire.encode_tracks(now, feed.snapshot(now)))
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:   # the daemon's loop offering its plans (at 20 Hz here)
            bridge.offer("plan", wire.encode_plan(VehiclePlan("1", time.time(), 0.1 * np.arange(31), plan,
                                                            np.tile(0.01 * np.eye(2), (31, 1, 1)), 0.5)))
            time.sleep(0.05)
        for s_ in (sub, *subs):
            s_.undeclare()
        pose = others[sm.POSE_STAMPED].pose
        assert [pose.position.x, pose.position.y, pose.position.z, pose.orientation.w] == [1.0, 2.0, 10.0, 1.0]
        assert sorted(d.id for d in others[sm.DETECTION3D_ARRAY].detections) == ["lead", "o1", "o2"]
        (status,) = others[sm.DIAGNOSTIC_ARRAY].status
        values = {v.key: v.value for v in status.values}
        # planning, but the last detection is seconds old: WARN, and why
        assert (status.level, status.message, values["mode"], values["tracks"], values["ros2_accepted"]) == \
            (1, "planning; the obstacle feed is silent", "OFFBOARD", "3", "3")
        times = [g[0] for g in got]
        assert len(got) >= 25 and (len(got) - 1) / (times[-1] - times[0]) >= 9.0, len(got)
        seqs = [g[2][0] for g in got]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))   # every sample numbered, none skipped
        mp = next(t for t in _tokens(obs) if "/MP/" in t and "%smpc%path" in t)
        assert {g[2][2] for g in got} == {graph.gid(mp)}              # the GID of the Path's token
        np.testing.assert_allclose([[p.pose.position.x, p.pose.position.z] for p in got[-1][1].poses],
                                   plan[:, [0, 2]])
        assert got[-1][1].header.frame_id == "map"
    finally:
        obs.close()
        bridge.close()
    wait_until(lambda: not [t for t in _tokens_after(router) if f"/{zid}/" in t], 10.0, "tokens gone at close")


def _tokens_after(router: str) -> list[str]:
    s = _client(router)
    try:
        return _tokens(s)
    finally:
        s.close()


def fuzzed(sch: Schema, n: int, seed: int) -> list[bytes]:
    """n payloads, each refused by construction: garbage, cut or padded messages, and
    well-formed ones whose every detection is wrong (frame, id, stamp, size, numbers, covariance,
    far outside the world, too large, too old)."""
    rng = np.random.default_rng(seed)
    good = arrays(sch, 8, 3, seed, time.time())
    w, w_cam = (ArrayWriter(sch, f, (0.0, 0.0, 0.0), 0.0, 20.0) for f in ("map", "camera_link"))
    bad_dets = [
        lambda now: ("o1", now, np.array([1.0, 2.0]), 2.0, np.array([[1.0, 2.0], [2.0, 1.0]])),   # not PSD
        lambda now: ("o1", now, np.array([1e4, 2.0]), 2.0, None),                                 # outside the world
        lambda now: ("o1", now, np.array([1.0, 2.0]), 80.0, None),                                # too large
        lambda now: ("o1", now - 100.0, np.array([1.0, 2.0]), 2.0, None),                         # too old
        lambda now: ("o1", now + 100.0, np.array([1.0, 2.0]), 2.0, None),                         # from the future
        lambda now: ("", now, np.array([1.0, 2.0]), 2.0, None),                                   # no id
        lambda now: ("o 1", now, np.array([1.0, 2.0]), 2.0, None),                                # a bad id
        lambda now: ("o1", now, np.array([np.nan, 2.0]), 2.0, None),                              # NaN
        lambda now: ("o1", now, np.array([1.0, 2.0]), 0.0, None),                                 # no size
    ]
    out = []
    for i in range(n):
        k = i % 5
        g = good[i % len(good)]
        if k == 0:
            head = b"\x00\x01\x00\x00" if rng.random() < 0.5 else b""
            out.append(head + rng.bytes(int(rng.integers(0, 600))))
        elif k == 1:
            out.append(g[:int(rng.integers(0, len(g)))])
        elif k == 2:
            out.append(g + rng.bytes(int(rng.integers(4, 64))))   # up to 3 are CDR's legal end padding
        elif k == 3:
            b = bytearray(g)
            b[1] = int(rng.choice([2, 3, 7, 16]))   # an encapsulation kind rosbags cannot read
            out.append(bytes(b))
        else:
            now = time.time()
            dets = [bad_dets[int(j)](now) for j in rng.integers(0, len(bad_dets), int(rng.integers(1, 4)))]
            writer = w_cam if rng.random() < 0.1 else w   # an unknown frame, whatever the detections
            out.append(sch.serialize(writer.message(now, dets), sm.DETECTION3D_ARRAY))
    return out


def test_ten_thousand_fuzzed_payloads_all_refused_and_counted(router: str) -> None:
    bridge, feed = _bridge(router, queue_depth=20_000)   # room for all: every payload decoded, none shed
    sch = bridge.schema
    payloads = fuzzed(sch, 10_000, seed=30)
    pubs = _client(router)
    try:
        t = sch.types[sm.DETECTION3D_ARRAY]
        pub = pubs.declare_publisher(graph.data_key(0, "/detections", t.dds_name, t.type_hash),
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, 10.0, "the bridge's subscription matched")
        for i, p in enumerate(payloads):
            pub.put(p, attachment=graph.encode_attachment(i + 1, time.time_ns(), bytes(16)))
        wait_until(lambda: bridge.stats.received == len(payloads), 120.0, "every payload received")
        s = bridge.stats_dict()
        assert s["rejected_messages"] == len(payloads) and s["accepted"] == 0 and s["empty"] == s["shed"] == 0, s
        assert feed.stats.accepted == 0 and feed.track_count() == 0
        # every refusal has its cause: the codec's for what never decoded, the feed's own for the rest
        assert s["rejected"]["cdr"] >= 4 * len(payloads) // 5 - 5
        assert s["rejected"]["feed"] == sum(feed.stats.rejected.values()) > 0
        assert {"covariance", "implausible", "stamp", "id", "non_finite", "radius"} <= set(feed.stats.rejected) \
            | set(s["rejected"])
        time.sleep(0.5)   # nothing more arrives: none was counted twice
        assert bridge.stats.received == len(payloads)
    finally:
        pubs.close()
        bridge.close()
