"""The plan payload smpc.vehicle.plan/2 (contracts.wire): round trip, each malformed field
rejected by its cause, what a plan may claim (Plausibility), and any JSON or bytes rejected
with a WireError, never another exception."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import VehiclePlan

NOW = 1.7e9
BOX = ((-60.0, -10.0, 0.0), (70.0, 60.0, 30.0))
TIMES = 0.1 * np.arange(31)


def plan(vid: str = "2", stamp: float = NOW - 0.2, speed: float = 3.0, var: float = 0.05) -> VehiclePlan:
    pos = np.column_stack([-20.0 + speed * TIMES, np.full(31, 25.0), np.full(31, 10.0)])
    covs = np.array([[[var + 0.01 * k, 0.01], [0.01, var]] for k in range(31)])
    return VehiclePlan(vid, stamp, TIMES, pos, covs, 0.45, "holding", 3)


def payload(**kw: Any) -> bytes:
    obj = json.loads(wire.encode_plan(plan()))
    obj.update(kw)
    return json.dumps(obj, allow_nan=True).encode()


def test_a_plan_round_trips() -> None:
    p = plan()
    q = wire.decode_plan(wire.encode_plan(p))
    assert (q.vehicle_id, q.stamp, q.radius_m, q.phase, q.priority) == ("2", p.stamp, 0.45, "holding", 3)
    np.testing.assert_allclose(q.times_s, p.times_s, atol=1e-6)                    # 1 us on the wire
    np.testing.assert_allclose(q.positions_enu_m, p.positions_enu_m, atol=5e-5)   # 0.1 mm on the wire
    np.testing.assert_array_equal(q.covs_enu_m2, p.covs_enu_m2)                    # exact
    obj = json.loads(wire.encode_plan(p))
    assert obj["schema"] == "smpc.vehicle.plan/2" and obj["frame"] == "world_enu" and obj["id"] == "2"


BAD = {
    "schema": (dict(schema="smpc.vehicle.plan/1"), "schema"),
    "frame": (dict(frame="wgs84"), "frame"),
    "id": (dict(id="a/b"), "id"),
    "stamp": (dict(stamp=-1.0), "stamp"),
    "times not from 0": (dict(times=(TIMES + 0.1).tolist()), "plan"),
    "times decreasing": (dict(times=TIMES[::-1].tolist()), "plan"),
    "times with a boolean": (dict(times=[0.0, True]), "type"),
    "positions short": (dict(positions=[[0.0, 0.0, 10.0]] * 30), "type"),
    "positions of 2": (dict(positions=[[0.0, 0.0]] * 31), "type"),
    "positions with a string": (dict(positions=[["0", 0.0, 10.0]] * 31), "type"),
    "positions NaN": (dict(positions=[[float("nan"), 0.0, 10.0]] * 31), "non_finite"),
    "positions past float": (dict(positions=[[10 ** 400, 0.0, 10.0]] * 31), "non_finite"),
    "covariance asymmetric": (dict(covariances=[[[1.0, 0.5], [0.0, 1.0]]] * 31), "covariance"),
    "covariance negative": (dict(covariances=[[[-1.0, 0.0], [0.0, 1.0]]] * 31), "covariance"),
    "covariances ragged": (dict(covariances=[[[1.0, 0.0], [0.0]]] * 31), "type"),
    "radius": (dict(radius=0.0), "radius"),
    "phase": (dict(phase="dancing"), "type"),
    "priority": (dict(priority=1.5), "type"),
    "missing times": (dict(times=None), "type"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_each_malformed_field_is_rejected_by_its_cause(case: str) -> None:
    kw, cause = BAD[case]
    with pytest.raises(wire.WireError) as e:
        wire.decode_plan(payload(**kw))
    assert e.value.cause == cause


def test_a_missing_field_is_named() -> None:
    obj = json.loads(payload())
    del obj["covariances"]
    with pytest.raises(wire.WireError, match="covariances") as e:
        wire.decode_plan(json.dumps(obj))
    assert e.value.cause == "missing_field"


def _implausible(p: VehiclePlan, limits: wire.Plausibility | None = None) -> str:
    with pytest.raises(wire.WireError) as e:
        wire.check_plausible(p, limits or wire.Plausibility(), NOW, BOX)
    return e.value.cause


def test_a_plan_cannot_take_a_flight() -> None:
    """Plausible: a 3 m/s plan in the world. Not: 30 m/s between stages, a stage far outside the
    world, a covariance of 1000 m^2, a 15 m radius, 300 stages, a 100 s span, a stamp 10 s ahead
    or 10 s old."""
    wire.check_plausible(plan(), wire.Plausibility(), NOW, BOX)
    assert _implausible(plan(speed=30.0)) == "implausible"
    far = plan()
    far_pos = far.positions_enu_m.copy()
    far_pos[-1, 0] = 500.0
    assert _implausible(VehiclePlan("2", far.stamp, TIMES, far_pos, far.covs_enu_m2, 0.5)) == "implausible"
    assert _implausible(plan(var=1000.0)) == "implausible"
    p = plan()
    assert _implausible(VehiclePlan("2", p.stamp, TIMES, p.positions_enu_m, p.covs_enu_m2, 15.0)) == "implausible"
    t300 = 0.1 * np.arange(300)
    long = VehiclePlan("2", p.stamp, t300, np.tile([0.0, 25.0, 10.0], (300, 1)), np.tile(np.eye(2), (300, 1, 1)), 0.5)
    assert _implausible(long) == "implausible"
    t_span = 4.0 * np.arange(26)
    span = VehiclePlan("2", p.stamp, t_span, np.tile([0.0, 25.0, 10.0], (26, 1)), np.tile(np.eye(2), (26, 1, 1)), 0.5)
    assert _implausible(span) == "implausible"
    assert _implausible(plan(stamp=NOW + 10.0)) == "stamp"
    assert _implausible(plan(stamp=NOW - 10.0)) == "stamp"


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=40)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(st.dictionaries(st.sampled_from(["schema", "id", "stamp", "frame", "times", "positions", "covariances",
                                        "radius", "phase", "priority", "x"]), json_values, max_size=5))
def test_any_json_over_a_plan_decodes_or_is_a_wire_error(obj: dict[str, object]) -> None:
    base = json.loads(payload())
    try:
        p = wire.decode_plan(json.dumps({**base, **obj}, allow_nan=True))
    except wire.WireError as e:
        assert e.cause in wire.WireError.CAUSES
        return
    assert isinstance(p, VehiclePlan) and np.isfinite(p.positions_enu_m).all()


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=300))
def test_any_bytes_are_a_wire_error(data: bytes) -> None:
    with pytest.raises(wire.WireError):
        wire.decode_plan(data)
