"""Hostile and absurd detections (issue 13's first findings): rejected and counted by cause,
never raised, never steering; bounded work whatever a publisher sends."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from smpc_offboard.contracts import wire
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.zenoh_feed import ObstacleFeed

NOW = 1.7e9
BOX = ((-60.0, -10.0, 0.0), (70.0, 60.0, 30.0))


def _feed(**tracker: int) -> ObstacleFeed:
    return ObstacleFeed(None, ObstacleTracker(TrackerConfig(**tracker)), wall_clock=lambda: NOW,  # type: ignore[arg-type]
                        box=BOX)


def _det(oid: str = "o1", **kw: object) -> bytes:
    msg = {"schema": wire.DETECTION, "id": oid, "stamp": NOW - 0.05, "frame": "world_enu", "shape": "cylinder",
           "position": [5.0, 25.0], "radius": 5.0, **kw}
    return json.dumps(msg).encode()


def test_each_absurd_detection_is_rejected_by_its_cause() -> None:
    f = _feed()
    cases = {
        b"[" * 30_000 + b"]" * 30_000: "parse",                                   # deeper than the stack
        _det(radius=10 ** 400): "non_finite",                                     # past the float range
        _det(position=[1.0, 10 ** 400]): "non_finite",
        _det(radius=1e6): "implausible",
        _det(measurement_covariance=[[1e300, 0.0], [0.0, 1e300]]): "implausible",
        _det(stamp=NOW + 1e6): "stamp",                                           # from the future
        _det(position=[5000.0, 25.0]): "implausible",                             # far out of the world
    }
    for payload, cause in cases.items():
        assert f.handle("smpc/obstacles/o1/detection", payload) is False
        assert f.stats.rejected[cause] >= 1, cause
    assert sum(f.stats.rejected.values()) == len(cases) and f.tracker.tracks == {}
    assert f.handle("smpc/obstacles/o1/detection", _det()) is True  # and a genuine one still goes in


def test_a_future_stamp_never_poisons_a_real_track() -> None:
    f = _feed()
    assert f.handle("smpc/obstacles/o2/detection", _det("o2", stamp=NOW - 0.1))
    assert not f.handle("smpc/obstacles/o2/detection", _det("o2", stamp=NOW + 1e6))
    for k in range(10):  # the genuine detections that follow are all taken
        assert f.handle("smpc/obstacles/o2/detection", _det("o2", stamp=NOW - 0.09 + 0.01 * k))
    assert f.stats.late == 0


def test_ten_thousand_new_ids_keep_the_tracks_bounded() -> None:
    f = _feed(max_tracks=64)
    for i in range(10_000):
        f.handle(f"smpc/obstacles/x{i}/detection", _det(f"x{i}", stamp=NOW - 1.0 + i * 1e-5))
    assert len(f.tracker.tracks) == 64 and f.tracker.evicted == 10_000 - 64
    assert set(f.tracker.tracks) == {f"x{i}" for i in range(10_000 - 64, 10_000)}  # the freshest kept
    preds = f.predictions(NOW, np.arange(1, 31) * 0.1)
    assert len(preds) == 64


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5),
    max_leaves=30)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["schema", "id", "stamp", "frame", "shape", "position", "radius",
                                        "measurement_covariance", "x"]), json_values, max_size=9))
def test_any_json_object_is_taken_or_rejected_never_raised(obj: dict[str, object]) -> None:
    f = _feed()
    base = json.loads(_det())
    payload = json.dumps({**base, **obj}, allow_nan=True).encode()
    ok = f.handle("smpc/obstacles/o1/detection", payload)
    assert ok == ("o1" in f.tracker.tracks)
    assert f.stats.received == 1 and (ok or sum(f.stats.rejected.values()) + f.stats.late == 1)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_are_rejected_and_counted(data: bytes) -> None:
    f = _feed()
    assert f.handle("smpc/obstacles/o1/detection", data) is False
    assert sum(f.stats.rejected.values()) == 1


@pytest.mark.long
@pytest.mark.parametrize("kind", ["detection", "track"])
def test_ten_thousand_fuzzed_payloads_per_kind_all_counted(kind: str) -> None:
    """10,000 generated payloads of each kind into one feed: sent = accepted + rejected +
    late, nothing raised, every prediction finite (the CI versions above run fewer)."""
    f = _feed()
    sent = 0

    @settings(max_examples=10_000, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(st.dictionaries(st.sampled_from(["schema", "id", "stamp", "frame", "shape", "position", "radius",
                                            "measurement_covariance", "position_covariance", "velocity",
                                            "velocity_covariance", "position_velocity_covariance", "model",
                                            "mode_probabilities", "last_seen"]), json_values, max_size=6))
    def one(obj: dict[str, object]) -> None:
        nonlocal sent
        base = json.loads(_det() if kind == "detection" else _track_payload())
        f.handle(f"smpc/obstacles/o1/{kind}", json.dumps({**base, **obj}, allow_nan=True).encode())
        sent += 1

    one()
    s = f.stats
    assert sent >= 10_000 and s.received == sent == s.accepted + sum(s.rejected.values()) + s.late, (sent, s)
    for p in f.predictions(NOW, np.arange(1, 31) * 0.1):
        assert np.all(np.isfinite(p.means_enu_m)) and np.all(np.isfinite(p.covs_enu_m2))


def _track_payload() -> bytes:
    return json.dumps({"schema": wire.TRACK, "id": "o1", "stamp": NOW - 0.05, "frame": "world_enu",
                       "shape": "cylinder", "radius": 2.0, "model": "static", "position": [5.0, 25.0],
                       "position_covariance": [[0.1, 0.0], [0.0, 0.1]]}).encode()
