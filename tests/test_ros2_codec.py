"""The ROS 2 codec and rmw_zenoh's naming, without a network.

Known values: bytes captured from rmw_zenoh_cpp 0.2.13 (ROS 2 Jazzy's talker on domain 87) and
0.10.6 (Lyrical's cam2image on domain 77), as a public project's tests record them, and the
RIHS01 hashes seen on those keys. Every message type round-trips against rosbags' own
(de)serializer; the type hashes also against zenoh-ros2-sdk's own RIHS01 implementation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from smpc_offboard.contracts.types import Detection
from smpc_offboard.io.ros2 import codec, graph
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.config import FrameTransform
from smpc_offboard.io.ros2.schema import Schema
from tests.ros2_msgs import msg_files

TALKER_CHATTER = ("@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/11/MP/%/%/talker/%chatter/"
                  "std_msgs::msg::dds_::String_/"
                  "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
TALKER_ATTACHMENT = "0300000000000000dca5f02d39ace8181031b1bb10e2fda68e3b7018e216540748"
LYRICAL_CAM2IMAGE = ("@ros2_lv/77/1b98790c445491809533e78cc3304fd5/0/10/MP/%/%/cam2image/%lyrg%image_raw/"
                     "sensor_msgs::msg::dds_::Image_/"
                     "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47/::2,10:,:,:,,/backends:cpu:")
LYRICAL_CAM2IMAGE_GID = "3d71c655915d7801d6885bcb18590281"
PATH_JAZZY = "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"


@pytest.fixture(scope="module")
def sch() -> Schema:
    return Schema("jazzy")


def test_tokens_keys_and_gid_as_rmw_zenoh_writes_them() -> None:
    node = graph.Node(87, "78cf7f7f723020cd89f943acf3eb2710", "talker")
    string_hash = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    tok = node.endpoint_token(11, "MP", "/chatter", "std_msgs::msg::dds_::String_", string_hash, graph.Qos(True, 7))
    assert tok == TALKER_CHATTER
    assert node.token() == "@ros2_lv/87/78cf7f7f723020cd89f943acf3eb2710/0/0/NN/%/%/talker"
    seq, ts, gid = graph.decode_attachment(bytes.fromhex(TALKER_ATTACHMENT))
    assert (seq, gid) == (3, graph.gid(tok))            # the talker's GID is its token's XXH3-128
    assert 1.7e18 < ts < 1.9e18                          # ns since 1970
    assert graph.encode_attachment(seq, ts, gid).hex() == TALKER_ATTACHMENT
    assert graph.gid(LYRICAL_CAM2IMAGE).hex() == LYRICAL_CAM2IMAGE_GID
    assert graph.data_key(87, "/chatter", "std_msgs::msg::dds_::String_", "H") == \
        "87/chatter/std_msgs::msg::dds_::String_/H"
    assert graph.Qos(False, 10).token() == "2::,10:,:,:,,"
    assert graph.Qos(True, 42).token() == "::,:,:,:,,"  # rmw_zenoh's defaults are written as nothing
    assert graph.qualify("smpc/path", "/drone1") == "/drone1/smpc/path"
    assert graph.qualify("/diagnostics", "/drone1") == "/diagnostics"
    with pytest.raises(ValueError):
        graph.decode_attachment(b"\x03\x00")


def test_type_hashes_known_and_independent(sch: Schema, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from zenoh_ros2_sdk.utils import get_type_hash

    assert sch.types[sm.PATH].type_hash == PATH_JAZZY
    assert sch.types[sm.DETECTION3D_ARRAY].dds_name == "vision_msgs::msg::dds_::Detection3DArray_"
    defs = msg_files(sch, tmp_path)
    for name, t in sch.types.items():   # zenoh-ros2-sdk hashes the .msg text on its own
        deps = {n: defs[n] for n in defs if n != name}
        assert get_type_hash(name, defs[name], deps) == t.type_hash, name
    humble = Schema("humble")
    assert {t.type_hash for t in humble.types.values()} == {"TypeHashNotSupported"}
    assert humble.gid_size == 24 and len(graph.gid("x", humble.gid_size)) == 24


def _array(sch: Schema, frame: str, dets: list[dict], t_array: float = 100.0) -> bytes:  # type: ignore[type-arg]
    out = []
    for d in dets:
        cov = np.zeros(36)
        cov[[0, 1, 6, 7, 14]] = [d.get("vxx", 0.04), d.get("vxy", 0.0), d.get("vxy", 0.0), d.get("vyy", 0.09), 0.5]
        pose = codec.ros_pose(sch, d["p"])
        results = [] if d.get("no_results") else [
            sch.msg("vision_msgs/msg/ObjectHypothesisWithPose",
                    hypothesis=sch.msg("vision_msgs/msg/ObjectHypothesis", class_id="c", score=s),
                    pose=sch.msg("geometry_msgs/msg/PoseWithCovariance",
                                 pose=codec.ros_pose(sch, np.asarray(d["p"]) + off), covariance=cov))
            for s, off in ((0.2, 100.0), (0.9, 0.0))]   # the best hypothesis wins, not the first
        box = sch.msg("vision_msgs/msg/BoundingBox3D", center=pose,
                      size=sch.msg("geometry_msgs/msg/Vector3", x=d.get("sx", 4.0), y=d.get("sy", 3.0), z=1.0))
        out.append(sch.msg("vision_msgs/msg/Detection3D", header=codec.ros_header(sch, d.get("t", 100.5), ""),
                           results=results, bbox=box, id=d.get("id", "o1")))
    return sch.serialize(sch.msg(sm.DETECTION3D_ARRAY, header=codec.ros_header(sch, t_array, frame),
                                 detections=out), sm.DETECTION3D_ARRAY)


def test_detections_in_the_world_frame(sch: Schema) -> None:
    yaw = math.radians(90.0)
    odom = FrameTransform("odom", (10.0, -5.0, 0.0), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
    frames = codec.FrameMap("map", [odom])
    got = codec.detections_from_array(sch, _array(sch, "map", [{"p": (1.0, 2.0, 3.0)}]), frames, "circumscribed")
    (d,) = got
    assert isinstance(d, Detection)
    np.testing.assert_allclose(d.position_enu_m, [1.0, 2.0])
    np.testing.assert_allclose(d.measurement_cov_m2, [[0.04, 0.0], [0.0, 0.09]])
    assert d.radius_m == pytest.approx(2.5) and d.stamp == pytest.approx(100.5)
    # in odom, turned 90 deg and moved: x_odom -> +y world, y_odom -> -x world
    (e,) = codec.detections_from_array(sch, _array(sch, "odom", [{"p": (1.0, 2.0, 0.0), "vxx": 0.04, "vyy": 0.09}]),
                                       frames, "inscribed")
    assert isinstance(e, Detection)
    np.testing.assert_allclose(e.position_enu_m, [10.0 - 2.0, -5.0 + 1.0], atol=1e-12)
    np.testing.assert_allclose(e.measurement_cov_m2, [[0.09, 0.0], [0.0, 0.04]], atol=1e-12)
    assert e.radius_m == pytest.approx(1.5)   # the circle in a 4 x 3 box
    (f,) = codec.detections_from_array(sch, _array(sch, "map", [{"p": (7.0, 8.0, 0.0), "no_results": True}]),
                                       frames, "inscribed")
    assert isinstance(f, Detection) and f.measurement_cov_m2 is None   # the box's centre, no covariance
    np.testing.assert_allclose(f.position_enu_m, [7.0, 8.0])


@pytest.mark.parametrize(("frame", "det", "cause"), [
    ("camera", {"p": (1.0, 2.0, 0.0)}, "frame"),
    ("map", {"p": (1.0, 2.0, 0.0), "id": ""}, "id"),
    ("map", {"p": (1.0, 2.0, 0.0), "t": 0.0}, "stamp"),
    ("map", {"p": (1.0, 2.0, 0.0), "sx": 0.0}, "radius"),
    ("map", {"p": (1.0, 2.0, 0.0), "sy": float("nan")}, "radius"),
    ("map", {"p": (float("inf"), 2.0, 0.0)}, "non_finite"),
])
def test_a_bad_detection_is_refused_with_its_cause_and_the_others_kept(sch: Schema, frame: str, det: dict,  # type: ignore[type-arg]
                                                                        cause: str) -> None:
    frames = codec.FrameMap("map")
    t = 0.0 if det.get("t") == 0.0 else 100.5
    good = {"p": (3.0, 4.0, 0.0), "id": "ok"}
    # a detection's zero stamp falls back to the array's: both zero here
    payload = _array(sch, frame, [{**det, "t": t}, good], t_array=0.0 if t == 0.0 else 100.0) if frame == "map" else \
        _array(sch, frame, [det])
    got = codec.detections_from_array(sch, payload, frames, "inscribed")
    assert isinstance(got[0], codec.Rejected) and got[0].cause == cause
    if frame == "map":
        assert isinstance(got[1], Detection) and got[1].obstacle_id == "ok"


def test_a_payload_that_is_no_message_is_refused_as_cdr(sch: Schema) -> None:
    good = _array(sch, "map", [{"p": (1.0, 2.0, 0.0)}])
    frames = codec.FrameMap("map")
    for bad in (good[:-5], good + bytes(9), b"", b"\x00\x01\x00\x00", bytes(range(200))):
        with pytest.raises(codec.Rejected) as e:
            codec.detections_from_array(sch, bad, frames, "inscribed")
        assert e.value.cause == "cdr"


def test_pose_input(sch: Schema) -> None:
    cov = np.zeros(36)
    cov[0], cov[7] = 0.25, 0.16
    msg = sch.msg(sm.POSE_COV_STAMPED, header=codec.ros_header(sch, 50.25, "map"),
                  pose=sch.msg("geometry_msgs/msg/PoseWithCovariance", pose=codec.ros_pose(sch, (5.0, 6.0, 1.0)),
                               covariance=cov))
    d = codec.detection_from_pose(sch, sch.serialize(msg, sm.POSE_COV_STAMPED), codec.FrameMap("map"), "o9", 3.0)
    assert (d.obstacle_id, d.radius_m, d.stamp) == ("o9", 3.0, pytest.approx(50.25))
    np.testing.assert_allclose(d.position_enu_m, [5.0, 6.0])
    np.testing.assert_allclose(d.measurement_cov_m2, [[0.25, 0.0], [0.0, 0.16]])


def test_every_output_round_trips_through_rosbags(sch: Schema) -> None:
    rng = np.random.default_rng(5)
    plan = rng.uniform(-50, 50, (30, 3))
    msg = codec.path_message(sch, 1000.25, "map", 0.1 * np.arange(30), plan)
    p = sch.deserialize(sch.serialize(msg, sm.PATH), sm.PATH)
    assert p.header.frame_id == "map" and len(p.poses) == 30
    np.testing.assert_allclose([[q.pose.position.x, q.pose.position.y, q.pose.position.z] for q in p.poses], plan)
    np.testing.assert_allclose([codec.stamp_s(q.header.stamp) for q in p.poses], 1000.25 + 0.1 * np.arange(30),
                               atol=1e-6)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    s = sch.deserialize(sch.serialize(codec.pose_message(sch, 7.5, "map", (1, 2, 3), q), sm.POSE_STAMPED),
                        sm.POSE_STAMPED)
    o = s.pose.orientation
    np.testing.assert_allclose([o.w, o.x, o.y, o.z], q)   # (w, x, y, z) in, ROS's fields out
    tracks = [("o1", 5.0, np.array([1.0, 2.0]), np.array([[0.5, 0.1], [0.1, 0.3]])),
              ("o2", 2.0, np.array([-3.0, 4.0]), np.eye(2) * 0.02)]
    t = sch.deserialize(sch.serialize(codec.tracks_message(sch, 9.0, "map", tracks, 20.0), sm.DETECTION3D_ARRAY),
                        sm.DETECTION3D_ARRAY)
    assert [d.id for d in t.detections] == ["o1", "o2"]
    c = t.detections[0].results[0].pose.covariance.reshape(6, 6)
    np.testing.assert_allclose(c[:2, :2], tracks[0][3])
    assert t.detections[1].bbox.size.x == 4.0 and t.detections[1].bbox.center.position.z == 10.0
    back = codec.detections_from_array(sch, sch.serialize(codec.tracks_message(sch, 9.0, "map", tracks, 20.0),
                                                          sm.DETECTION3D_ARRAY), codec.FrameMap("map"), "inscribed")
    assert [(d.obstacle_id, d.radius_m) for d in back if isinstance(d, Detection)] == [("o1", 5.0), ("o2", 2.0)]
    m = sch.deserialize(sch.serialize(codec.markers_message(sch, 9.0, "map", tracks, 20.0), sm.MARKER_ARRAY),
                        sm.MARKER_ARRAY)
    assert [(k.ns, k.action) for k in m.markers] == [("", 3)] + [("obstacles", 0), ("covariance", 0)] * 2
    ell = m.markers[4]   # o2's ellipse: 2 sigma of 0.02 m^2 each way
    assert ell.scale.x == pytest.approx(4 * math.sqrt(0.02)) and ell.scale.y == pytest.approx(4 * math.sqrt(0.02))
    g = sch.deserialize(sch.serialize(codec.diagnostics_message(sch, 3.0, "n", "hw", "warn", "text",
                                                                {"a": 1, "b": "x"}), sm.DIAGNOSTIC_ARRAY),
                        sm.DIAGNOSTIC_ARRAY)
    (st,) = g.status
    assert (st.level, st.name, st.message, [(v.key, v.value) for v in st.values]) == \
        (1, "n", "text", [("a", "1"), ("b", "x")])
