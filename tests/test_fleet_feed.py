"""The other vehicles' plans as the daemon takes them (io.fleet.PlanFeed), without a network:
the latest of each kept, ours left out, every rejection counted by cause, stale plans dropped,
the clocks' offset measured and said; any payload taken or counted, never raised."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import VehiclePlan
from smpc_offboard.core.fleet.plans import NeighbourConfig
from smpc_offboard.io.fleet import MIN_SAMPLES_FOR_WARNING, PlanFeed

NOW = 1.7e9
BOX = ((-60.0, -10.0, 0.0), (70.0, 60.0, 30.0))
TIMES = 0.1 * np.arange(31)


class Clock:
    def __init__(self) -> None:
        self.t = NOW

    def __call__(self) -> float:
        return self.t


def _plan(vid: str = "2", stamp: float = NOW - 0.1, x0: float = 0.0) -> VehiclePlan:
    pos = np.column_stack([x0 + 3.0 * TIMES, np.full(31, 25.0), np.full(31, 10.0)])
    return VehiclePlan(vid, stamp, TIMES, pos, np.tile(0.05 * np.eye(2), (31, 1, 1)), 0.5)


def _feed(clock: Clock | None = None, **cfg: Any) -> tuple[PlanFeed, list[tuple[str, dict[str, Any]]]]:
    said: list[tuple[str, dict[str, Any]]] = []
    f = PlanFeed(None, "1", NeighbourConfig(**cfg), box=BOX, wall_clock=clock or Clock(),
                 on_event=lambda k, fields: said.append((k, fields)))
    return f, said


def test_the_latest_plan_of_each_other_vehicle_is_kept() -> None:
    f, said = _feed()
    assert f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan("2", NOW - 0.2)))
    assert f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan("2", NOW - 0.1, x0=1.0)))
    assert not f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan("2", NOW - 0.15)))   # late, out of order
    assert f.handle("smpc/vehicles/3/plan", wire.encode_plan(_plan("3")))
    assert not f.handle("smpc/vehicles/1/plan", wire.encode_plan(_plan("1")))               # ours, heard back
    assert not f.handle("smpc/vehicles/4/plan", wire.encode_plan(_plan("5")))               # key and id differ
    plans = {p.vehicle_id: p for p in f.plans(NOW)}
    assert sorted(plans) == ["2", "3"] and plans["2"].positions_enu_m[0, 0] == 1.0
    s = f.stats_dict()
    assert (s["received"], s["accepted"], s["out_of_order"], s["own"], s["rejected"], s["neighbours"]) == \
        (5, 3, 1, 1, {"id": 1}, 2)
    assert [k for k, _ in said] == ["heard", "heard"]


def test_a_plan_older_than_the_timeout_is_dropped_and_said() -> None:
    clock = Clock()
    f, said = _feed(clock, timeout_s=1.0)
    f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan("2", NOW - 0.1)))
    assert len(f.plans(NOW + 0.8)) == 1
    assert f.plans(NOW + 0.95) == [] and f.stats.dropped_stale == 1
    assert said[-1] == ("lost", {"vehicle": "2", "timeout_s": 1.0})


def test_implausible_plans_are_rejected_by_cause() -> None:
    f, _ = _feed()
    fast = _plan()
    fast = VehiclePlan("2", fast.stamp, TIMES, fast.positions_enu_m * [30.0, 1.0, 1.0], fast.covs_enu_m2, 0.5)
    assert not f.handle("smpc/vehicles/2/plan", wire.encode_plan(fast))
    assert not f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan(stamp=NOW + 3.0)))
    assert not f.handle("smpc/vehicles/2/plan", b"{")
    assert f.stats.rejected == {"implausible": 1, "stamp": 1, "parse": 1} and f.count() == 0


def test_the_clocks_offset_is_measured_and_said_once() -> None:
    """Plans of vehicle 2 stamped 0.3 s ahead of our clock (its clock ahead: the bound 0.05 s
    broken), of vehicle 3 arriving 0.4 s after their stamps (a slow network or clocks apart):
    each said once, after enough samples; the least delay measured per neighbour."""
    clock = Clock()
    f, said = _feed(clock, clock_offset_bound_s=0.05)
    for k in range(MIN_SAMPLES_FOR_WARNING + 10):
        clock.t = NOW + 0.1 * k
        f.handle("smpc/vehicles/2/plan", wire.encode_plan(_plan("2", clock.t + 0.3)))
        f.handle("smpc/vehicles/3/plan", wire.encode_plan(_plan("3", clock.t - 0.4 - 0.01 * (k % 3))))
    clocks = [(k, d["vehicle"]) for k, d in said if k.startswith("clock")]
    assert clocks == [("clock_ahead", "2"), ("clock_late", "3")]
    delay = f.stats_dict()["delay"]
    assert delay["2"]["min_ms"] == -300.0 and (delay["3"]["min_ms"], delay["3"]["max_ms"], delay["3"]["n"]) == \
        (400.0, 420.0, 30)


def test_the_vehicles_remembered_are_bounded() -> None:
    f, _ = _feed(max_neighbours=2)
    for i in range(100):
        f.handle(f"smpc/vehicles/v{i}/plan", wire.encode_plan(_plan(f"v{i}")))
    assert f.count() == f.max_vehicles == 16 and f.stats.rejected["too_many"] == 100 - 16


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=10),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=40)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.dictionaries(st.sampled_from(["schema", "id", "stamp", "frame", "times", "positions", "covariances",
                                        "radius", "phase", "priority"]), json_values, max_size=4),
       st.sampled_from(["2", "3"]))
def test_any_payload_is_taken_or_counted_never_raised(obj: dict[str, object], vid: str) -> None:
    f, _ = _feed()
    base = json.loads(wire.encode_plan(_plan(vid)))
    ok = f.handle(f"smpc/vehicles/{vid}/plan", json.dumps({**base, **obj}, allow_nan=True).encode())
    s = f.stats
    assert s.received == 1 == s.accepted + sum(s.rejected.values()) + s.out_of_order
    assert ok == (f.count() == 1)
    for p in f.plans(NOW):
        assert np.isfinite(p.positions_enu_m).all() and np.isfinite(p.covs_enu_m2).all()
