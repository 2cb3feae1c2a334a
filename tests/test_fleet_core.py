"""Other vehicles' plans as predictions (core.fleet): known answers for age, offsets, staleness;
the tracking-error estimate; the keep-right rule."""

from __future__ import annotations

import numpy as np
import pytest

from smpc_offboard.contracts.types import ObstaclePrediction, VehiclePlan
from smpc_offboard.core.control.config import ObstacleConfig
from smpc_offboard.core.control.rows import ObstacleRows
from smpc_offboard.core.fleet.plans import NeighbourConfig, predict_batch, predict_plan, predict_plans
from smpc_offboard.core.fleet.tracking_error import TrackingError

TIMES = 0.1 * np.arange(31)


def _plan(vid: str = "2", stamp: float = 100.0, v: tuple[float, float] = (2.0, 0.0), var: float = 0.04,
          radius: float = 0.5) -> VehiclePlan:
    pos = np.column_stack([v[0] * TIMES, v[1] * TIMES, np.full(31, 10.0)])
    return VehiclePlan(vid, stamp, TIMES, pos, np.tile(var * np.eye(2), (31, 1, 1)), radius)


def test_a_plan_is_predicted_at_the_receivers_stages() -> None:
    """Received 0.2 s after it was made: the stage 0.1 s ahead is the plan's 0.3 s; the
    covariance is the plan's plus the clock offset's (2 m/s x 0.05 s)^2 plus the age past fresh
    (0.05 s x 1 m^2/s) plus the receiver's own."""
    cfg = NeighbourConfig(fresh_s=0.15, stale_growth_m2_s=1.0, clock_offset_bound_s=0.05)
    own = np.tile(0.01 * np.eye(2), (30, 1, 1))
    p = predict_plan(_plan(), 100.2, TIMES[1:], cfg, own)
    assert p is not None and p.obstacle_id == "vehicle/2" and p.source == "vehicle" and p.radius_m == 0.5
    np.testing.assert_allclose(p.means_enu_m[0], [0.6, 0.0])
    np.testing.assert_allclose(p.covs_enu_m2[0], (0.04 + 0.1 ** 2 + 0.05 + 0.01) * np.eye(2), atol=1e-12)
    # past the plan's end (3 s): held there, widening by the growth
    last = p.means_enu_m[-1]
    np.testing.assert_allclose(last, [6.0, 0.0])
    assert p.covs_enu_m2[-1, 0, 0] == pytest.approx(0.04 + 0.1 ** 2 + 0.05 + 0.2 + 0.01)


def test_stale_and_future_plans_are_dropped_and_the_nearest_kept() -> None:
    cfg = NeighbourConfig(timeout_s=1.0, max_neighbours=2)
    assert predict_plan(_plan(stamp=100.0), 101.01, TIMES[1:], cfg) is None          # too old
    assert predict_plan(_plan(stamp=100.0), 99.5, TIMES[1:], cfg) is None            # from the future
    plans = [_plan(str(i), 100.0, (0.0, 0.0)) for i in range(4)]
    plans = [VehiclePlan(str(i), 100.0, TIMES, np.tile([10.0 * i, 0.0, 10.0], (31, 1)),
                         np.tile(0.04 * np.eye(2), (31, 1, 1)), 0.5) for i in range(4)]
    kept = predict_plans(plans, 100.1, TIMES[1:], cfg, own_pos_enu_m=np.array([25.0, 0.0, 10.0]))
    assert sorted(p.obstacle_id for p in kept) == ["vehicle/2", "vehicle/3"]


def test_a_bad_plan_is_refused() -> None:
    for bad in (dict(times_s=TIMES[::-1]), dict(covs_enu_m2=np.tile(-np.eye(2), (31, 1, 1))), dict(radius_m=0.0),
                dict(phase="dancing"), dict(positions_enu_m=np.full((31, 3), np.nan))):
        args = dict(vehicle_id="2", stamp=1.0, times_s=TIMES, positions_enu_m=np.zeros((31, 3)),
                    covs_enu_m2=np.tile(np.eye(2), (31, 1, 1)), radius_m=0.5)
        args.update(bad)
        with pytest.raises(ValueError):
            VehiclePlan(**args)  # type: ignore[arg-type]


def test_the_tracking_error_is_measured_per_stage() -> None:
    """A vehicle that drifts 1 m/s east of plans that say it stays put is 0.1 k m off each
    plan's stage k: it publishes (0.1 k)^2 there (plus the floor), the floor at stage 0."""
    te = TrackingError(30, 0.1, floor_m2=0.01, weight=0.05)
    t = 0.0
    for _ in range(400):
        plan = np.column_stack([np.full(31, t), np.zeros(31), np.zeros(31)])   # says: stay at x = t
        te.add_plan(t, plan)
        t = round(t + 0.1, 10)
        te.observe(t, np.array([t, 0.0, 0.0]))   # 0.1 m east of each earlier plan per stage of its age
    covs = te.covs()
    assert covs.shape == (31, 2, 2)
    np.testing.assert_allclose(covs[0], 0.01 * np.eye(2), atol=1e-12)
    assert covs[10, 0, 0] == pytest.approx(0.01 + 1.0 ** 2, rel=0.05)   # 10 stages of 0.1 m/stage drift: 1 m
    assert covs[30, 0, 0] == pytest.approx(0.01 + 3.0 ** 2, rel=0.05)
    assert covs[10, 1, 1] == pytest.approx(0.01, abs=1e-6)


def test_past_its_horizon_the_error_grows_by_the_allowance_and_is_capped() -> None:
    """The same drift measured only up to 1 s: stage 10 as measured (1 m^2), then 1 m^2 per
    second of the stage past it (the allowance for revisions), the largest eigenvalue capped:
    stage 30 would be 1 + 2 east (capped at 2.5) and 0 + 2 north."""
    te = TrackingError(30, 0.1, floor_m2=0.01, weight=0.05, horizon_s=1.0, growth_m2_s=1.0, max_variance_m2=2.5)
    assert te.checkpoints == [1, 2, 5, 10]
    t = 0.0
    for _ in range(400):
        te.add_plan(t, np.column_stack([np.full(31, t), np.zeros(31), np.zeros(31)]))
        t = round(t + 0.1, 10)
        te.observe(t, np.array([t, 0.0, 0.0]))
    covs = te.covs()
    assert covs[10, 0, 0] == pytest.approx(0.01 + 1.0, rel=0.05)
    assert covs[20, 0, 0] == pytest.approx(0.01 + 1.0 + 1.0, rel=0.05)
    assert covs[20, 1, 1] == pytest.approx(0.01 + 1.0, rel=1e-6)
    assert covs[30, 0, 0] == pytest.approx(2.5, rel=1e-9)          # 3.01 capped
    assert covs[30, 1, 1] == pytest.approx(0.01 + 2.0, rel=1e-6)
    assert np.linalg.eigvalsh(covs).max() <= 2.5 + 1e-9


def test_another_vehicle_is_first_passed_keeping_right() -> None:
    rows = ObstacleRows(ObstacleConfig(), max_obstacles=4, n_stages=30)
    lin = np.tile([0.0, 0.0], (30, 1))
    cov = np.tile(0.04 * np.eye(2), (30, 1, 1))
    ahead_right = [ObstaclePrediction("vehicle/7", 0.5, np.tile([6.0, -0.2], (30, 1)), cov, source="vehicle"),
                   ObstaclePrediction("tree", 0.5, np.tile([12.0, -0.2], (30, 1)), cov)]
    rows.geometry(ahead_right, lin, np.zeros(2), np.array([1.0, 0.0]))
    # both a little right of travel: the tree is passed on the side we are (its left), the other
    # vehicle on our right all the same (kept on our left)
    assert rows.sides == {"vehicle/7": -1.0, "tree": 1.0}
    rows2 = ObstacleRows(ObstacleConfig(vehicles_keep_right=False), max_obstacles=4, n_stages=30)
    right = [ObstaclePrediction("vehicle/7", 0.5, np.tile([6.0, -0.2], (30, 1)), cov, source="vehicle")]
    rows2.geometry(right, lin, np.zeros(2), np.array([1.0, 0.0]))
    assert rows2.sides == {"vehicle/7": 1.0}


def test_the_batched_prediction_is_predict_plans_specification() -> None:
    """Many neighbours at once (predict_batch, the tick's form) against predict_plan one by one:
    ages from fresh to stale and from a clock ahead, stages past the plans' ends, the own
    covariance added; equal to rtol 1e-12, in the plans' order."""
    rng = np.random.default_rng(11)
    times = 0.1 * np.arange(31)
    offsets = 0.1 * np.arange(1, 31)
    cfg = NeighbourConfig()
    own = np.tile(0.07 * np.eye(2), (30, 1, 1))
    plans = []
    for j in range(12):
        pos = np.column_stack([np.cumsum(rng.normal(0.3, 0.2, (31, 2)), axis=0), np.full(31, 10.0)])
        m = rng.normal(size=(31, 2, 2))
        plans.append(VehiclePlan(str(j), 100.0 - rng.uniform(-0.1, 0.9), times, pos,
                                 0.05 * np.eye(2) + 0.1 * m @ np.swapaxes(m, 1, 2), 0.5))
    batch = predict_batch(plans, 100.0, offsets, cfg, own)
    for pl, b in zip(plans, batch):
        one = predict_plan(pl, 100.0, offsets, cfg, own)
        assert one is not None and b.obstacle_id == one.obstacle_id and b.source == "vehicle"
        np.testing.assert_allclose(b.means_enu_m, one.means_enu_m, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b.covs_enu_m2, one.covs_enu_m2, rtol=1e-12, atol=1e-12)
    stale = VehiclePlan("s", 100.0 - 5.0, times, plans[0].positions_enu_m, plans[0].covs_enu_m2, 0.5)
    odd = VehiclePlan("o", 99.8, 0.2 * np.arange(31), plans[1].positions_enu_m, plans[1].covs_enu_m2, 0.5)
    got = predict_plans([plans[0], stale, odd, plans[1]], 100.0, offsets, cfg, own)
    assert [p.obstacle_id for p in got] == ["vehicle/0", "vehicle/o", "vehicle/1"]   # stale dropped, order kept
    want_odd = predict_plan(odd, 100.0, offsets, cfg, own)
    assert want_odd is not None
    np.testing.assert_allclose(got[1].covs_enu_m2, want_odd.covs_enu_m2, rtol=1e-12)


def test_the_fleet_step_benchmark_replays_with_its_neighbours(capsys: pytest.CaptureFixture[str]) -> None:
    """tools.bench_solver --neighbours: K distinct plans 6-20 m about the vehicle; its run
    prints one row with the step's figures with and without them."""
    import json

    from tools import bench_solver

    sc, cfg, seq = bench_solver.record("attitude", 30, 10, 5)
    plans = bench_solver.neighbour_plans(seq[0][0], 15, cfg.horizon, cfg.mpc_dt_s)
    assert len(plans) == 15 and len({p.vehicle_id for p in plans}) == 15
    d = [float(np.hypot(*(p.positions_enu_m[0, :2] - seq[0][0].pos_enu_m[:2]))) for p in plans]
    assert 6.0 <= min(d) and max(d) <= 20.0
    assert bench_solver.main(["--neighbours", "15", "--steps", "5", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["neighbours"] == 15 and row["median_ms_15"] > 0 and row["median_ms_0"] > 0
