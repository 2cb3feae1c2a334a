"""Tracks as an input beside detections: the track payload, its prediction, and which source
the daemon uses per obstacle (sources.py), against known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import Detection, TrackEstimate
from smpc_offboard.core.tracking.sources import ObstacleSources, SourcesConfig, preselect
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig, predict_estimate, predict_many
from smpc_offboard.io.zenoh_feed import ObstacleFeed

NOW = 1.7e9
BOX = ((-60.0, -10.0, 0.0), (70.0, 60.0, 30.0))
OFFS = np.arange(1, 31) * 0.1


def _tracker(model: str, n: int = 40, v: tuple[float, float] = (0.5, 0.0)) -> ObstacleTracker:
    tr = ObstacleTracker(TrackerConfig(model=model))  # type: ignore[arg-type]
    rng = np.random.default_rng(3)
    for k in range(n):
        t = NOW - 2.0 + 0.05 * k
        pos = np.array([5.0, 25.0]) + np.asarray(v) * 0.05 * k + rng.normal(0, 0.1, 2)
        tr.update(Detection("o1", t, pos, 2.0, 0.01 * np.eye(2)))
    return tr


@pytest.mark.parametrize("model", ["static", "constant_velocity", "auto"])
def test_a_track_sent_is_predicted_as_the_tracker_predicts_it(model: str) -> None:
    """encode -> decode -> predict_estimate equals the publisher's own tracker.predict."""
    tr = _tracker(model)
    est = tr.estimate(tr.tracks["o1"])
    got = wire.decode_track(wire.encode_track(est))
    assert got.model == model and got.mode_probabilities == est.mode_probabilities
    assert (got.velocity_enu_m_s is None) == (model == "static")
    np.testing.assert_allclose(got.joint_cov(), est.joint_cov(), rtol=1e-12)
    want = tr.predict(NOW + 0.3, OFFS)[0]
    m, c = predict_estimate(got, NOW + 0.3, OFFS, tr.cfg)
    np.testing.assert_allclose(m, want.means_enu_m, atol=1e-12)
    np.testing.assert_allclose(c, want.covs_enu_m2, atol=1e-12)


def test_prediction_of_an_estimate_known_answers() -> None:
    cfg = TrackerConfig(drift_m2_s=0.01, accel_noise_m_s2=0.5, unobserved_grace_s=1.0, unobserved_growth_m2_s=0.2)
    c0 = np.array([[0.3, 0.1], [0.1, 0.2]])
    still = TrackEstimate("a", 100.0, 1.0, [1.0, 2.0], c0)
    m, c = predict_estimate(still, 100.5, np.array([0.0, 2.0]), cfg)
    np.testing.assert_allclose(m, [[1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_allclose(c[1], c0 + 0.01 * 2.5 * np.eye(2))         # drift over h = 2.5 s
    vc, xc = 0.04 * np.eye(2), np.array([[0.01, 0.0], [0.0, 0.02]])
    moving = TrackEstimate("b", 100.0, 1.0, [0.0, 0.0], c0, model="constant_velocity", velocity_enu_m_s=[1.0, -2.0],
                           velocity_cov_m2_s2=vc, position_velocity_cov_m2_s=xc)
    m, c = predict_estimate(moving, 100.0, np.array([3.0]), cfg)
    np.testing.assert_allclose(m[0], [3.0, -6.0])
    want = c0 + 3.0 * (xc + xc.T) + 9.0 * vc + 0.25 * 27.0 / 3.0 * np.eye(2)
    np.testing.assert_allclose(c[0], want)
    # unobserved past the grace: C += g (unseen + tau - grace) I
    late = TrackEstimate("a", 100.0, 1.0, [1.0, 2.0], c0, last_seen=100.0)
    _, c = predict_estimate(late, 103.0, np.array([1.0]), cfg)
    np.testing.assert_allclose(c[0], c0 + 0.01 * 4.0 * np.eye(2) + 0.2 * (3.0 + 1.0 - 1.0) * np.eye(2))


def test_a_mixed_batch_is_predicted_as_each_estimate_alone() -> None:
    """predict_many groups estimates (held, moving, mixed modes, unobserved): each row equals
    predict_estimate of that estimate alone, bit for bit, in the order given."""
    cfg = TrackerConfig(drift_m2_s=0.01, accel_noise_m_s2=0.5, unobserved_grace_s=1.0, unobserved_growth_m2_s=0.2)
    c0 = np.array([[0.3, 0.1], [0.1, 0.2]])
    vc, xc = 0.04 * np.eye(2), np.array([[0.01, 0.003], [-0.002, 0.02]])
    ests = [TrackEstimate("a", 100.0, 1.0, [1.0, 2.0], c0),
            TrackEstimate("b", 99.5, 1.0, [0.0, 0.0], c0, model="constant_velocity", velocity_enu_m_s=[1.0, -2.0],
                          velocity_cov_m2_s2=vc, position_velocity_cov_m2_s=xc),
            TrackEstimate("c", 100.1, 2.0, [5.0, 2.0], 2 * c0, last_seen=97.0),
            TrackEstimate("d", 100.0, 1.0, [3.0, 1.0], c0, model="auto", velocity_enu_m_s=[0.2, 0.1],
                          velocity_cov_m2_s2=vc, position_velocity_cov_m2_s=xc,
                          mode_probabilities=(("static", 0.7), ("constant_velocity", 0.3)), last_seen=98.5),
            TrackEstimate("e", 100.0, 1.0, [3.0, 1.0], c0, model="auto", velocity_enu_m_s=[0.2, 0.1],
                          velocity_cov_m2_s2=vc, position_velocity_cov_m2_s=xc)]
    offs = np.linspace(0.1, 2.0, 20)
    m, c = predict_many(ests, 100.4, offs, cfg)
    assert m.shape == (5, 20, 2) and c.shape == (5, 20, 2, 2)
    for i, e in enumerate(ests):
        mi, ci = predict_estimate(e, 100.4, offs, cfg)
        np.testing.assert_array_equal(m[i], mi)
        np.testing.assert_array_equal(c[i], ci)
    # the mixture's growth differs from the plain constant-velocity growth (d against e)
    assert not np.array_equal(c[3], c[4])
    m0, c0_ = predict_many([], 100.0, offs, cfg)
    assert m0.shape == (0, 20, 2) and c0_.shape == (0, 20, 2, 2)


def _track(oid: str = "o1", **kw: object) -> bytes:
    msg = {"schema": wire.TRACK, "id": oid, "stamp": NOW - 0.05, "frame": "world_enu", "shape": "cylinder",
           "radius": 2.0, "model": "constant_velocity", "position": [5.0, 25.0],
           "position_covariance": [[0.1, 0.0], [0.0, 0.1]], "velocity": [0.5, 0.0],
           "velocity_covariance": [[0.01, 0.0], [0.0, 0.01]],
           "position_velocity_covariance": [[0.0, 0.0], [0.0, 0.0]], **kw}
    return json.dumps({k: v for k, v in msg.items() if v is not None}).encode()


def _feed(**sources: float) -> tuple[ObstacleFeed, list[float]]:
    clock = [100.0]
    f = ObstacleFeed(None, ObstacleTracker(), wall_clock=lambda: NOW, clock=lambda: clock[0],  # type: ignore[arg-type]
                     box=BOX, sources=SourcesConfig(**sources))  # type: ignore[arg-type]
    return f, clock


def test_each_bad_track_is_rejected_by_its_cause() -> None:
    f, _ = _feed()
    cases = {
        _track(model="kalman"): "type",
        _track(velocity=None): "missing_field",                                   # cv without a velocity
        _track(position_velocity_covariance=[[1.0, 0.0], [0.0, 1.0]]): "covariance",  # joint not PSD
        _track(position_covariance=[[0.1, 0.05], [0.0, 0.1]]): "covariance",      # not symmetric
        _track(mode_probabilities={"static": 0.7, "constant_velocity": 0.7}): "type",
        _track(last_seen=NOW + 10.0): "stamp",                                    # seen after its stamp
        _track(frame="wgs84"): "frame",
        _track(radius=1e6): "implausible",
        _track(velocity=[300.0, 0.0]): "implausible",                             # faster than 20 m/s
        _track(velocity_covariance=[[1e6, 0.0], [0.0, 1e6]]): "implausible",
        _track(stamp=NOW + 1e6, last_seen=NOW - 1.0): "stamp",                    # from the future
        _track(position=[5000.0, 25.0]): "implausible",
        _track("o2"): "id",                                                       # key of o1, id o2
    }
    for payload, cause in cases.items():
        before = f.stats.rejected[cause]
        assert f.handle("smpc/obstacles/o1/track", payload) is False
        assert f.stats.rejected[cause] == before + 1, (payload[:120], dict(f.stats.rejected))
    assert f.track_count() == 0
    assert f.handle("smpc/obstacles/o1/track", _track()) is True
    assert f.stats.accepted == 1 and f.track_count() == 1


def test_tracks_alone_detections_alone_and_both_for_one_id() -> None:
    f, clock = _feed(track_stale_s=1.0)
    det = wire.encode_detection(Detection("o2", NOW - 0.05, [20.0, 25.0], 2.0))
    assert f.handle("smpc/obstacles/o1/track", _track())
    assert f.handle("smpc/obstacles/o2/detection", det)
    preds = {p.obstacle_id: p for p in f.predictions(NOW, OFFS)}
    assert preds["o1"].source == "track" and preds["o2"].source == "detections"
    # the track carries o1 at 0.5 m/s: 3.05 s after its stamp, 1.525 m along
    assert preds["o1"].means_enu_m[-1, 0] == pytest.approx(5.0 + 0.5 * 3.05)
    # detections of o1 too: the track is used, the detections counted as shadowed
    for k in range(5):
        clock[0] += 0.05
        f.handle("smpc/obstacles/o1/detection",
                 wire.encode_detection(Detection("o1", NOW - 0.04 + 0.01 * k, [5.0, 25.0], 2.0)))
    src = f.stats_dict()["sources"]
    assert src["shadowed"] == {"detections": 5} and src["both"] == {"o1": "track"}  # type: ignore[index]
    assert {p.obstacle_id: p.source for p in f.predictions(NOW, OFFS)} == {"o1": "track", "o2": "detections"}
    # the track goes silent for more than track_stale_s while detections go on: they take over
    clock[0] += 1.5
    f.handle("smpc/obstacles/o1/detection", wire.encode_detection(Detection("o1", NOW, [5.0, 25.0], 2.0)))
    assert {p.obstacle_id: p.source for p in f.predictions(NOW, OFFS)}["o1"] == "detections"
    assert f.stats_dict()["sources"]["switches"] == 1  # type: ignore[index]
    # a fresh track takes it back; an older stamp than the last track's is late, dropped
    assert f.handle("smpc/obstacles/o1/track", _track(stamp=NOW - 0.01))
    assert not f.handle("smpc/obstacles/o1/track", _track(stamp=NOW - 0.02))
    assert {p.obstacle_id: p.source for p in f.predictions(NOW, OFFS)}["o1"] == "track"
    assert f.stats_dict()["sources"]["tracks_late"] == 1  # type: ignore[index]
    assert f.track_count() == 2


def test_received_tracks_are_capped_and_expire() -> None:
    tracker = ObstacleTracker(TrackerConfig(max_tracks=8, max_age_s=5.0))
    s = ObstacleSources(tracker)
    for i in range(20):
        e = TrackEstimate(f"x{i}", NOW - 1.0 + 0.01 * i, 1.0, [float(i), 0.0], 0.1 * np.eye(2))
        assert s.add_track(e, 100.0)
    assert len(s.received) == 8 and s.stats.tracks_evicted == 12
    assert sorted(s.received) == sorted(f"x{i}" for i in range(12, 20))    # the stalest went
    assert s.expire(NOW + 3.5) == [] and len(s.expire(NOW + 10.0)) == 8
    assert s.count() == 0 and s.stats.tracks_expired == 8


def test_preselect_keeps_what_can_come_near_over_the_horizon() -> None:
    """Of 50 obstacles only k are predicted: the nearest by clearance, a fast one from afar
    counted by how far it can go in the horizon."""
    ests = [("detections", TrackEstimate(f"s{i}", NOW, 1.0, [10.0 + i, 0.0], 0.1 * np.eye(2))) for i in range(50)]
    fast = TrackEstimate("fast", NOW, 1.0, [40.0, 0.0], 0.1 * np.eye(2), model="constant_velocity",
                         velocity_enu_m_s=[-10.0, 0.0])
    got = preselect([*ests, ("track", fast)], np.zeros(3), 6, 3.0)
    assert {e.obstacle_id for _, e in got} == {"s0", "s1", "s2", "s3", "s4", "fast"}
    assert preselect(ests, None, 6, 3.0) == ests  # no position: all


def test_the_ticks_prediction_work_is_bounded_by_the_preselection() -> None:
    f, _ = _feed(preselect_factor=2)
    for i in range(60):
        f.handle(f"smpc/obstacles/x{i}/track", _track(f"x{i}", position=[float(i) - 30.0, 25.0]))
    assert f.track_count() == 60
    preds = f.predictions(NOW, OFFS, np.array([0.0, 25.0, 5.0]), max_obstacles=5)
    ids = {p.obstacle_id for p in preds}
    assert len(preds) == 10 and ids >= {f"x{i}" for i in range(26, 35)}, sorted(ids)  # the nearest (25/35 tie)
    assert len(f.predictions(NOW, OFFS)) == 60


_json = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
                     lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
                     max_leaves=12)
_FIELDS = ["stamp", "radius", "model", "position", "position_covariance", "velocity", "velocity_covariance",
           "position_velocity_covariance", "mode_probabilities", "last_seen", "frame", "shape", "id"]


@settings(max_examples=2000, deadline=None, derandomize=True)
@given(field=st.sampled_from(_FIELDS), value=_json)
def test_fuzzed_tracks_are_counted_never_raised(field: str, value: object) -> None:
    """A track with one field replaced by any JSON value: accepted or rejected with a cause,
    never raised; received = accepted + rejected + late."""
    f, _ = _feed()
    payload = json.loads(_track())
    payload[field] = value
    ok = f.handle("smpc/obstacles/o1/track", json.dumps(payload).encode())
    s = f.stats
    assert s.received == 1 == s.accepted + sum(s.rejected.values()) + s.late
    if ok:
        p = f.predictions(NOW, OFFS)[0]
        assert np.all(np.isfinite(p.means_enu_m)) and np.all(np.isfinite(p.covs_enu_m2))
