import json
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, Setpoint, VehicleState


def test_vehicle_state_shapes_checked() -> None:
    s = VehicleState(0.0, [0, 0, 1], [0, 0, 0], [1, 0, 0, 0])
    assert s.pos_enu_m.shape == (3,) and not s.pos_enu_m.flags.writeable
    with pytest.raises(ValueError, match="pos_enu_m"):
        VehicleState(0.0, [0, 0], [0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        VehicleState(0.0, [0, 0, math.nan], [0, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="unit quaternion"):
        VehicleState(0.0, [0, 0, 0], [0, 0, 0], [2, 0, 0, 0])


def _one_of_each() -> list[object]:
    from smpc_offboard.contracts.types import TrackEstimate, VehiclePlan
    q = [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]   # 45 degrees of yaw
    return [Detection("o1", 1.0, np.array([1.0, 2.0]), 1.5, 0.1 * np.eye(2)),
            TrackEstimate("o2", 2.0, 1.0, np.zeros(2), np.eye(2), "constant_velocity", np.ones(2),
                          np.eye(2), np.zeros((2, 2)), (("cv", 0.9), ("static", 0.1)), 1.5),
            VehicleState(3.0, [0, 0, 1], [1, 0, 0], q, [0.1, 0.0, 0.0], armed=True, mode="OFFBOARD", landed=False),
            *ObstaclePrediction.many(["o3", "o4"], [2.0, 1.0], np.zeros((2, 3, 2)), np.tile(np.eye(2), (2, 3, 1, 1)),
                                     ["detection", "vehicle"], [(), (("cv", 1.0),)]),
            Setpoint(q, 14.7, 0.5, [0.0, 0.1, 0.0]),
            VehiclePlan("2", 4.0, 0.1 * np.arange(3), np.zeros((3, 3)), np.tile(0.01 * np.eye(2), (3, 1, 1)), 0.5,
                        "holding", 3)]


def test_values_unpickled_are_checked_and_read_only_again() -> None:
    """The ROS 2 bridge's process pickles its detections to the daemon: what arrives is built
    by the constructor (writable arrays were a numba specialization compiled on arrival), for
    every value of the contracts, however it was made (ObstaclePrediction.many too)."""
    import dataclasses

    from smpc_offboard.contracts.types import _Rebuilt
    values = _one_of_each()
    assert {type(v) for v in values} == set(_Rebuilt.__subclasses__())   # a new one is added here
    for cls in _Rebuilt.__subclasses__():   # what __reduce__ needs: every field the constructor's, positional
        assert all(f.init and not f.kw_only for f in dataclasses.fields(cls)), cls
    for v in values:
        back = pickle.loads(pickle.dumps(v))
        arrays = {k: a for k, a in vars(back).items() if isinstance(a, np.ndarray)}
        assert arrays and all(not a.flags.writeable for a in arrays.values()), type(v)
        for k, a in arrays.items():   # (a quaternion is normalized again: equal to the last bit or so)
            np.testing.assert_allclose(a, getattr(v, k), rtol=1e-15, atol=1e-15)
        assert {k: x for k, x in vars(back).items() if k not in arrays} == \
            {k: x for k, x in vars(v).items() if k not in arrays}
    # and checked again: a pickled value made wrong on the way does not arrive
    bad = pickle.dumps(Detection("o1", 1.0, np.array([1.0, 2.0]), 1.5)).replace(b"\x00\x00\x00\x00\x00\x00\xf0?",
                                                                               b"\x00\x00\x00\x00\x00\x00\xf8\x7f")
    with pytest.raises(ValueError, match="non-finite"):
        pickle.loads(bad)


def test_prediction_and_setpoint_checks() -> None:
    p = ObstaclePrediction("o1", 5.0, np.zeros((30, 2)), np.tile(np.eye(2), (30, 1, 1)))
    assert p.stages == 30
    with pytest.raises(ValueError, match="covs_enu_m2"):
        ObstaclePrediction("o1", 5.0, np.zeros((30, 2)), np.zeros((29, 2, 2)))
    with pytest.raises(ValueError, match="radius"):
        ObstaclePrediction("o1", -1.0, np.zeros((3, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="thrust_normalized"):
        Setpoint([1, 0, 0, 0], 10.0, 1.5)
    with pytest.raises(ValueError, match="non-finite"):
        Setpoint([1, 0, 0, 0], math.inf, 0.5)


ids = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=20)
num = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


def test_predictions_made_many_at_once_are_the_constructors() -> None:
    rng = np.random.default_rng(7)
    m, c = rng.normal(size=(3, 5, 2)), rng.normal(size=(3, 5, 2, 2))
    modes = ((), (("static", 0.3), ("constant_velocity", 0.7)), ())
    many = ObstaclePrediction.many(["a", "b", "c"], [1.0, 2.0, 0.5], m, c, ["detections", "track", "detections"], modes)
    for i, p in enumerate(many):
        one = ObstaclePrediction(("a", "b", "c")[i], (1.0, 2.0, 0.5)[i], m[i], c[i],
                                 source=("detections", "track", "detections")[i], mode_probabilities=modes[i])
        assert {k: v for k, v in vars(p).items() if "_enu_" not in k} == \
            {k: v for k, v in vars(one).items() if "_enu_" not in k}
        assert np.array_equal(p.means_enu_m, one.means_enu_m) and np.array_equal(p.covs_enu_m2, one.covs_enu_m2)
        assert not p.means_enu_m.flags.writeable and not p.covs_enu_m2.flags.writeable and p.stages == 5
        with pytest.raises(ValueError):
            p.means_enu_m.setflags(write=True)  # a view of the read-only copy: cannot be made writable
    m[0, 0, 0] = 99.0
    assert many[0].means_enu_m[0, 0] != 99.0  # a copy, not the caller's array
    with pytest.raises(ValueError, match="covs_enu_m2: expected shape 3x5x2x2"):
        ObstaclePrediction.many(["a", "b", "c"], [1.0] * 3, m, c[:, :4], ["d"] * 3, [()] * 3)
    with pytest.raises(ValueError, match="means_enu_m: non-finite"):
        ObstaclePrediction.many(["a"], [1.0], np.full((1, 5, 2), np.nan), c[:1], ["d"], [()])
    with pytest.raises(ValueError, match="radius_m: must be positive"):
        ObstaclePrediction.many(["a", "b"], [1.0, 0.0], m[:2], c[:2], ["d"] * 2, [()] * 2)
    with pytest.raises(ValueError, match="one each per prediction"):
        ObstaclePrediction.many(["a", "b"], [1.0], m[:2], c[:2], ["d"] * 2, [()] * 2)


@settings(max_examples=200, deadline=None)
@given(ids, st.floats(1.0, 2e9), num, num, st.floats(0.01, 100),
       st.one_of(st.none(), st.tuples(st.floats(0, 10), st.floats(0, 10), st.floats(-1, 1))))
def test_detection_round_trip(oid, stamp, x, y, r, cov) -> None:
    c = None
    if cov is not None:
        a, b, rho = cov
        c = np.array([[a, rho * math.sqrt(a * b)], [rho * math.sqrt(a * b), b]])
    d = Detection(oid, stamp, [x, y], r, c)
    back = wire.decode_detection(wire.encode_detection(d))
    assert back.obstacle_id == oid and back.stamp == stamp and back.radius_m == r
    np.testing.assert_array_equal(back.position_enu_m, [x, y])
    if c is not None:
        np.testing.assert_allclose(back.measurement_cov_m2, c)


GOOD = {"schema": wire.DETECTION, "id": "o1", "stamp": 1765700000.125, "frame": "world_enu",
        "shape": "cylinder", "position": [-20.3, 25.1], "radius": 5.0,
        "measurement_covariance": [[0.04, 0.0], [0.0, 0.04]]}


def _mut(**kw: object) -> bytes:
    d = dict(GOOD)
    for k, v in kw.items():
        if v is _DEL:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d).encode()


_DEL = object()

REJECT = [
    (b"{not json", "parse"),
    (b"\xff\xfe", "parse"),
    (b"[1, 2]", "not_object"),
    (_mut(schema="smpc.obstacle.detection/2"), "schema"),
    (_mut(schema=_DEL), "schema"),
    (_mut(frame="local_ned"), "frame"),
    (_mut(shape="sphere"), "shape_kind"),
    (_mut(position=_DEL), "missing_field"),
    (_mut(position=[1.0]), "type"),
    (_mut(position=["a", 1.0]), "type"),
    (b'{"schema":"smpc.obstacle.detection/1","id":"o1","stamp":1.0,"frame":"world_enu",'
     b'"shape":"cylinder","position":[NaN,1.0],"radius":5.0}', "non_finite"),
    (_mut(radius=0.0), "radius"),
    (_mut(radius=-2.0), "radius"),
    (_mut(measurement_covariance=[[1.0, 0.5], [0.4, 1.0]]), "covariance"),
    (_mut(measurement_covariance=[[1.0, 2.0], [2.0, 1.0]]), "covariance"),
    (_mut(id="a/b"), "id"),
    (_mut(id=7), "id"),
    (_mut(stamp=-1.0), "stamp"),
    (b"{" + b'"a":1,' * 20000 + b'"b":2}', "too_large"),
]


@pytest.mark.parametrize(("payload", "cause"), REJECT)
def test_every_rejection_cause(payload: bytes, cause: str) -> None:
    with pytest.raises(wire.WireError) as e:
        wire.decode_detection(payload)
    assert e.value.cause == cause


def test_good_example_decodes() -> None:
    d = wire.decode_detection(json.dumps(GOOD))
    assert d.obstacle_id == "o1" and d.radius_m == 5.0


def test_other_payload_round_trips() -> None:
    t = wire.Truth("o1", 1.0, (1.0, 2.0), 5.0, (0.1, 0.0))
    assert wire.decode_truth(wire.encode_truth(t)) == t
    s = wire.decode_vehicle_state(wire.encode_vehicle_state(1.0, [1, 2, 3], [0, 0, 0], "OFFBOARD", True))
    assert s["mode"] == "OFFBOARD" and s["position"] == [1.0, 2.0, 3.0]
    tr = wire.decode_tracks(wire.encode_tracks(1.0, [("o1", 5.0, np.zeros(2), np.eye(2))]))
    assert tr["tracks"][0]["id"] == "o1"
    with pytest.raises(wire.WireError):
        wire.decode_tracks(wire.encode_tracks(1.0, [("o1", 5.0, np.zeros(2), -np.eye(2))]))


def test_wgs84_detections_round_trip_through_the_anchor() -> None:
    """A detection as lat/lon (frame "wgs84") decodes to the same world ENU position, to the
    millimetre, with the world's anchor; without an anchor it is rejected, counted as "frame"."""
    from smpc_offboard.contracts import geodesy

    anchor = (47.3975172, 8.5461901, 488.0)
    d = Detection("o1", 1765700000.0, [-20.3, 25.1], 5.0, [[0.04, 0.0], [0.0, 0.04]])
    raw = wire.encode_detection(d, "wgs84", anchor)
    obj = json.loads(raw)
    assert obj["frame"] == "wgs84" and 47.0 < obj["position"][0] < 48.0
    back = wire.decode_detection(raw, anchor)
    np.testing.assert_allclose(back.position_enu_m, [-20.3, 25.1], atol=1e-3)
    with pytest.raises(wire.WireError) as e:
        wire.decode_detection(raw)
    assert e.value.cause == "frame"
    bad = json.dumps({**obj, "position": [123.0, 8.5]})
    with pytest.raises(wire.WireError) as e:
        wire.decode_detection(bad, anchor)
    assert e.value.cause == "position"
    # PX4 SIH's home sits at the env1 start with the shipped anchor
    np.testing.assert_allclose(geodesy.lla_to_world_enu(geodesy.PX4_SIH_DEFAULT_HOME, anchor), [-45.0, 25.0, 0.0],
                               atol=0.01)
