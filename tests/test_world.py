import numpy as np

from mock_vehicle.world import Detector, ObstacleWorld, normal_factor
from smpc_offboard.contracts.scenario import DetectorSpec, ObstacleSpec


def test_gaussian_redraws_on_schedule_with_the_given_covariance() -> None:
    o = ObstacleSpec(id="g", center_enu_m=(1.0, 2.0), radius_m=1.0, covariance_m2=((2.0, 0.5), (0.5, 1.0)),
                     redraw_hz=10.0)
    w = ObstacleWorld((o,), seed=3)
    pos = []
    for k in range(1, 5001):
        w.advance(k * 0.1)
        pos.append(w.obs[0].pos.copy())
    p = np.asarray(pos)
    assert len(np.unique(p[:, 0])) == len(p)  # a new draw every 0.1 s
    np.testing.assert_allclose(p.mean(axis=0), [1.0, 2.0], atol=0.06)
    np.testing.assert_allclose(np.cov(p.T), [[2.0, 0.5], [0.5, 1.0]], atol=0.12)


def test_the_kept_factor_draws_what_numpys_multivariate_normal_draws() -> None:
    # the world keeps one factor per covariance; its draws must be numpy's own, bit for bit
    # (recorded flights replay), for the paper's covariance and the motion step's
    for cov in (np.array([[2.0, 0.5], [0.5, 1.0]]), 0.04 * np.eye(2),
                0.09 * np.array([[1e-6 / 3, 1e-4 / 2], [1e-4 / 2, 1e-2]])):
        a, b = np.random.default_rng(11), np.random.default_rng(11)
        mean = np.array([3.0, -2.0])
        fac = normal_factor(cov)
        for _ in range(2000):
            assert np.array_equal(a.multivariate_normal(mean, cov), mean + b.standard_normal(2) @ fac)


def test_random_walk_and_constant_velocity_bounded() -> None:
    rw = ObstacleSpec(id="r", center_enu_m=(0.0, 0.0), radius_m=1.0, motion="random_walk", diffusion_m2_s=2.0,
                      max_offset_m=3.0)
    cv = ObstacleSpec(id="c", center_enu_m=(0.0, 0.0), radius_m=1.0, motion="constant_velocity",
                      velocity_enu_m_s=(1.0, 0.0), accel_noise_m_s2=1.0, max_speed_m_s=1.5)
    w = ObstacleWorld((rw, cv), seed=1)
    for k in range(1, 2001):
        w.advance(k * 0.05)
        assert np.linalg.norm(w.obs[0].pos) <= 3.0 + 1e-9
        assert np.linalg.norm(w.obs[1].vel) <= 1.5 + 1e-9
    assert np.linalg.norm(w.obs[1].pos) > 10.0


def test_detector_noise_dropout_delay_outage() -> None:
    o = ObstacleSpec(id="s", center_enu_m=(0.0, 0.0), radius_m=1.0, motion="static")
    w = ObstacleWorld((o,), seed=0)
    det = Detector(DetectorSpec(rate_hz=20.0, noise_m=0.5, dropout=0.3, delay_s=0.2), seed=9,
                   outages=[(10.0, 5.0)])
    got = []
    for k in range(0, 30 * 100 + 1):
        t = k * 0.01
        w.advance(t)
        if det.due(t):
            det.measure(t, w)
        for d in det.release(t):
            got.append((t, d))
    n_sched = 30 * 20 + 1
    assert det.silenced == 5 * 20
    assert abs(det.dropped / (n_sched - det.silenced) - 0.3) < 0.05
    assert all(abs(t - d.stamp - 0.2) < 0.011 for t, d in got)
    assert not any(10.0 <= d.stamp < 15.0 for _, d in got)
    z = np.array([d.position_enu_m for _, d in got])
    assert abs(z.std() - 0.5) < 0.05
