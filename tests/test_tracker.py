"""Tracker consistency on seeded runs of mock_vehicle.world (independent detections)."""

import logging

import numpy as np
import pytest
from scipy.stats import chi2

from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.contracts.scenario import DetectorSpec, ObstacleSpec
from smpc_offboard.contracts.types import Detection
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig

T0 = 1.7e9  # wall-clock-like stamps


def _run(spec: ObstacleSpec, seconds: float, seed: int, cfg: TrackerConfig, rate: float = 20.0,
         noise: float = 0.2, on_update=None) -> tuple[ObstacleTracker, ObstacleWorld]:
    w = ObstacleWorld((spec,), seed)
    det = Detector(DetectorSpec(rate_hz=rate, noise_m=noise), seed + 10_000)
    tr = ObstacleTracker(cfg)
    for k in range(int(seconds * rate) + 1):
        t = k / rate
        w.advance(t)
        if det.due(t):
            det.measure(t, w)
        for d in det.release(t):
            tr.update(Detection(d.obstacle_id, T0 + d.stamp, d.position_enu_m, d.radius_m, d.covariance_m2))
            if on_update:
                on_update(tr, w)
    return tr, w


PAPER = ObstacleSpec(id="o1", center_enu_m=(5.0, 25.0), radius_m=5.0, motion="gaussian",
                     covariance_m2=((1.0, 0.0), (0.0, 1.0)), redraw_hz=20.0)



def _assert_chi2_mean(values: list[float], dof: int) -> None:
    """The mean of n chi-square(dof) samples lies in the two-sided 99 % interval of chi2(dof n) / n."""
    n = len(values)
    lo, hi = chi2.ppf([0.005, 0.995], dof * n) / n
    assert lo <= np.mean(values) <= hi, np.mean(values)

# the static model is the paper's own (a fixed mean, a redraw); the default `auto` is tested below
STATIC = TrackerConfig(model="static")


def test_spread_converges_to_the_truth_on_the_papers_model() -> None:
    """60 s of 20 Hz detections: within 15 % in >= 95 of 100 seeds, 5 % on average."""
    errs = []
    for seed in range(100):
        tr, _ = _run(PAPER, 60.0, seed, STATIC)
        p = tr.predict(T0 + 60.0, np.arange(1, 31) * 0.1)[0]
        c = p.covs_enu_m2
        errs.append(float(np.max(np.abs(np.diag(c[0]) - 1.0))))
        assert np.allclose(c[0], c[-1], atol=0.02)  # flat over the horizon
    errs_a = np.asarray(errs)
    assert np.sum(errs_a <= 0.15) >= 95, np.sort(errs_a)[-6:]
    assert float(np.mean(errs_a)) <= 0.05


def test_static_model_nis_and_nees_in_chi_square_bounds() -> None:
    nis, nees = [], []
    for seed in range(40):
        samples: list[float] = []

        def collect(tr: ObstacleTracker, w: ObstacleWorld, samples: list[float] = samples) -> None:
            t = tr.tracks["o1"]
            if t.updates > 100:
                samples.append(t.last_nis)

        # the world's mean is fixed: the matched model has no drift (the default drift is
        # deliberately conservative for real obstacles)
        tr, _ = _run(PAPER, 30.0, 500 + seed, TrackerConfig(model="static", drift_m2_s=0.0), on_update=collect)
        nis.extend(samples[::20])  # thinned: NIS of a static mean is nearly independent
        t = tr.tracks["o1"]
        e = t.x - np.array(PAPER.center_enu_m)
        nees.append(float(e @ np.linalg.solve(t.p, e)))
    _assert_chi2_mean(nis, dof=2)
    _assert_chi2_mean(nees, dof=2)


CV = ObstacleSpec(id="c1", center_enu_m=(0.0, 0.0), radius_m=1.0, motion="constant_velocity",
                  velocity_enu_m_s=(1.0, -0.5), accel_noise_m_s2=0.3, max_speed_m_s=100.0)


def test_constant_velocity_nees_nis_and_growing_covariance() -> None:
    cfg = TrackerConfig(model="constant_velocity", accel_noise_m_s2=0.3)
    nees, nis = [], []
    for seed in range(60):
        last: list[float] = []
        tr, w = _run(CV, 20.0, seed, cfg, on_update=lambda tr, w, last=last: last.append(tr.tracks["c1"].last_nis))
        t = tr.tracks["c1"]
        ob = w.obs[0]
        truth = np.array([ob.pos[0], ob.vel[0], ob.pos[1], ob.vel[1]])
        e = t.x - truth
        nees.append(float(e @ np.linalg.solve(t.p, e)))
        nis.extend(last[50::25])
    _assert_chi2_mean(nees, dof=4)
    _assert_chi2_mean(nis, dof=2)
    p = tr.predict(T0 + 20.0, np.arange(1, 31) * 0.1)[0]
    tr_cov = np.trace(p.covs_enu_m2, axis1=1, axis2=2)
    assert np.all(np.diff(tr_cov) > 0) and tr_cov[-1] > 3 * tr_cov[0]
    np.testing.assert_allclose(p.means_enu_m[-1] - p.means_enu_m[0], 2.9 * t.x[[1, 3]], rtol=1e-9)


def _det(oid: str, t: float, x: float, y: float, r: float = 1.0) -> Detection:
    return Detection(oid, T0 + t, [x, y], r, np.eye(2) * 0.01)


def test_unobserved_tracks_widen_then_expire_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    tr = ObstacleTracker(TrackerConfig(model="static", max_age_s=5.0))
    for i in range(40):
        tr.update(_det("a", i * 0.05, 1.0, 2.0))
    c_fresh = tr.predict(T0 + 2.0, np.array([0.1]))[0].covs_enu_m2[0, 0, 0]
    c_stale = tr.predict(T0 + 4.5, np.array([0.1]))[0].covs_enu_m2[0, 0, 0]
    # 0.5 m^2/s after a 1 s grace: unseen 2.55 s + 0.1 s stage - 1 s
    assert c_stale - c_fresh == pytest.approx(0.5 * (2.55 + 0.1 - 1.0), abs=0.01)
    assert tr.expire(T0 + 4.0) == []
    with caplog.at_level(logging.WARNING):
        assert tr.expire(T0 + 7.5) == ["a"]
    assert "track a removed" in caplog.text and not tr.tracks


def test_late_out_of_order_and_fused_detections() -> None:
    tr = ObstacleTracker(TrackerConfig(max_lateness_s=0.5))
    for i in range(20):
        tr.update(_det("a", i * 0.05, 3.0, 4.0))
    n = tr.tracks["a"].updates
    assert tr.update(_det("a", 0.5, 3.0, 4.0))          # slightly late: used
    assert not tr.update(_det("a", -2.0, 30.0, 40.0))   # far too old: rejected, counted
    assert tr.rejected_late == 1 and tr.tracks["a"].updates == n + 1
    # two detections with the same stamp are fused (sequential updates)
    tr.update(_det("b", 1.0, 0.0, 0.0))
    tr.update(_det("b", 1.0, 0.2, 0.0))
    assert 0.0 < tr.tracks["b"].x[0] < 0.2
    ids = {p.obstacle_id for p in tr.predict(T0 + 1.0, np.array([0.1, 0.2]))}
    assert ids == {"a", "b"}


# --- auto: the IMM of the static and constant-velocity models ------------------------------
CROSSING = ObstacleSpec(id="o1", center_enu_m=(0.0, 20.0), radius_m=2.0, motion="constant_velocity",
                        velocity_enu_m_s=(0.8, -0.5), accel_noise_m_s2=0.3, max_speed_m_s=2.0)
PARKED = ObstacleSpec(id="o1", center_enu_m=(5.0, 25.0), radius_m=2.0, motion="static")
AUTO = TrackerConfig(model="auto")


def _cv_probability(tr: ObstacleTracker) -> float:
    e = tr.estimate(tr.tracks["o1"])
    assert e.model == "auto" and e.velocity_enu_m_s is not None
    mu = dict(e.mode_probabilities)
    assert mu["static"] + mu["constant_velocity"] == pytest.approx(1.0)
    return mu["constant_velocity"]


@pytest.mark.parametrize(("spec", "want_cv"), [(PAPER, False), (PARKED, False), (CROSSING, True)])
def test_auto_converges_to_the_model_of_the_motion(spec: ObstacleSpec, want_cv: bool) -> None:
    """12 seeds, 20 s at 20 Hz: the gaussian (paper's) and the parked obstacle end in the
    static model, the crossing one in constant velocity, with probability >= 0.9 in the median
    seed and >= 0.7 in 11 of 12 (the crossing one's random acceleration can all but stop it)."""
    p_cv = [_cv_probability(_run(spec, 20.0, seed, AUTO)[0]) for seed in range(12)]
    p_right = np.asarray(p_cv) if want_cv else 1.0 - np.asarray(p_cv)
    assert float(np.median(p_right)) >= 0.9 and int(np.sum(p_right >= 0.7)) >= 11, np.sort(p_right)[:5]


def _prediction_nees(spec: ObstacleSpec, seed: int, model: str = "auto", ahead_s: float = 0.0,
                     seconds: float = 20.0) -> tuple[float, float]:
    """(NEES, error m) of the predicted position ahead_s after the last detection against the
    obstacle's true position then (the crossing one: carried by its true velocity)."""
    tr, w = _run(spec, seconds, seed, TrackerConfig(model=model))  # type: ignore[arg-type]
    p = tr.predict(T0 + seconds, np.array([ahead_s]))[0]
    truth = w.obs[0].pos + ahead_s * w.obs[0].vel
    err = truth - p.means_enu_m[0]
    return float(err @ np.linalg.solve(p.covs_enu_m2[0], err)), float(np.linalg.norm(err))


@pytest.mark.parametrize("spec", [PAPER, CROSSING])
def test_auto_nees_in_chi_square_bounds_over_seeds(spec: ObstacleSpec) -> None:
    """The position the controller is given (mean and covariance, the spread included) is
    consistent with the true position: over 20 seeds the mean NEES lies in the 99 % interval
    of chi2(2 n) / n."""
    _assert_chi2_mean([_prediction_nees(spec, seed)[0] for seed in range(20)], 2)


def test_auto_predicts_a_crossing_obstacle_along_its_path() -> None:
    """3 s ahead, the crossing obstacle's true position is inside auto's 99 % ellipse in 19
    of 20 seeds; the static model's mean stays behind (> 2 m in the median of 8 seeds)."""
    inside = sum(_prediction_nees(CROSSING, seed, "auto", 3.0, 10.0)[0] <= chi2.ppf(0.99, 2) for seed in range(20))
    behind = [_prediction_nees(CROSSING, seed, "static", 3.0, 10.0)[1] for seed in range(8)]
    assert inside >= 19 and float(np.median(behind)) > 2.0, (inside, np.median(behind))


@pytest.mark.parametrize("model", ["static", "constant_velocity", "auto"])
def test_the_read_out_is_kept_between_updates_and_made_again_after_one(model: str) -> None:
    tr = ObstacleTracker(TrackerConfig(model=model))
    cov = 0.04 * np.eye(2)
    for k in range(12):
        tr.update(Detection("a", T0 + 0.1 * k, np.array([1.0 + 0.1 * k, 2.0]), 1.0, cov))
    first = tr.estimates()[0]
    assert tr.estimates()[0] is first  # read every tick: made once per update
    assert not tr.update(Detection("a", T0 - 5.0, np.array([9.0, 9.0]), 1.0, cov))  # rejected: kept
    assert tr.estimates()[0] is first
    tr.update(Detection("a", T0 + 1.2, np.array([3.0, 2.0]), 1.5, cov))
    after = tr.estimates()[0]
    assert after.stamp == pytest.approx(T0 + 1.2) and after.radius_m == 1.5
    fresh = tr._read_out(tr.tracks["a"])
    np.testing.assert_array_equal(after.position_enu_m, fresh.position_enu_m)
    np.testing.assert_array_equal(after.position_cov_m2, fresh.position_cov_m2)
    assert not np.array_equal(after.position_enu_m, first.position_enu_m)


def test_detections_that_claim_an_exact_position_do_not_break_the_filter() -> None:
    """A zero measurement covariance is valid on the wire; two such detections at one stamp
    used to leave every model a singular innovation covariance (LinAlgError in the feed)."""
    import numpy as np

    for model in ("static", "constant_velocity", "auto"):
        tr = ObstacleTracker(TrackerConfig(model=model))
        for k in range(30):
            stamp = 1.0 + 0.05 * (k // 2)     # each stamp twice
            assert tr.update(Detection("o", stamp, np.array([3.0, 4.0]), 1.0, np.zeros((2, 2))))
        (p,) = tr.predict(3.0, np.array([0.1, 0.2]))
        assert np.all(np.isfinite(p.means_enu_m)) and np.allclose(p.means_enu_m[0], [3.0, 4.0], atol=1e-3)
