"""smpc_offboard.tracker_kernels: the static tracker's compiled update gives filterpy's bits.

The reference below is the static model's update as tracker.py made it before the kernel:
filterpy's KalmanFilter predict and update (F = H = I, measurement noise R + S) and the spread
from the innovations in numpy. The tracker is fed the same seeded detections, with repeats of
a stamp and late detections among them, and must agree with it bit for bit after every one."""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from smpc_offboard import tracker_kernels
from smpc_offboard.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.types import Detection


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


class _Reference:
    """tracker.py's static update before tracker_kernels, on filterpy and numpy."""

    def __init__(self, d: Detection, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        self.kf = KalmanFilter(dim_x=2, dim_z=2)
        self.kf.x = d.position_enu_m.copy().reshape(2, 1)
        self.kf.F, self.kf.H = np.eye(2), np.eye(2)
        self.kf.P = self._r(d) + np.eye(2) * cfg.initial_spread_m2
        self.t = d.stamp
        self.vv_sum, self.corr_sum, self.n = np.zeros((2, 2)), np.zeros((2, 2)), 0
        self.spread = np.eye(2) * cfg.initial_spread_m2
        self.nis = math.nan

    def _r(self, d: Detection) -> np.ndarray:
        if d.measurement_cov_m2 is not None:
            return np.asarray(d.measurement_cov_m2, float).copy()
        return np.eye(2) * self.cfg.default_measurement_std_m ** 2

    def update(self, d: Detection) -> None:
        cfg, kf, r = self.cfg, self.kf, self._r(d)
        dt = d.stamp - self.t
        if dt > 0:
            kf.F, kf.Q = np.eye(2), np.eye(2) * cfg.drift_m2_s * dt
            kf.predict()
            self.t = d.stamp
        z = d.position_enu_m.reshape(2, 1)
        nu = z.ravel() - (kf.H @ kf.x).ravel()
        w = max(1.0 / (self.n + 1), 1.0 / cfg.spread_window)
        self.vv_sum = (1 - w) * self.vv_sum + w * (nu[:, None] * nu[None, :])
        self.corr_sum = (1 - w) * self.corr_sum + w * (kf.P + r)
        self.n += 1
        if self.n >= 10:
            s = self.vv_sum - self.corr_sum
            s = 0.5 * (s + s.T)
            ev, evec = np.linalg.eigh(s)
            self.spread = (evec * np.maximum(ev, 0.0)) @ evec.T
        else:
            self.spread = np.eye(2) * cfg.initial_spread_m2
        kf.update(z, R=r + self.spread)
        self.nis = float(kf.mahalanobis) ** 2


def test_static_update_is_filterpys_bit_for_bit() -> None:
    rng = np.random.default_rng(20261219)
    cfg = TrackerConfig(model="static", spread_window=40)  # a short window: the sums' weight settles in the run
    checked = spread_checked = 0
    for trial in range(40):
        centre = rng.normal(size=2) * 20.0
        spread_true = np.diag(rng.uniform(0.1, 2.0, 2))
        t = 1.7e9 + trial
        ref: _Reference | None = None
        tr = ObstacleTracker(cfg)
        for k in range(120):
            roll = rng.random()
            # mostly 20 Hz; a stamp repeated, a late detection, a long gap now and then
            t += 0.05 if roll < 0.8 else 0.0 if roll < 0.87 else -0.03 if roll < 0.95 else 0.7
            pos = rng.multivariate_normal(centre, spread_true) + rng.normal(scale=0.2, size=2)
            cov = None if trial % 2 else np.diag(rng.uniform(0.02, 0.08, 2))
            d = Detection("o", t, pos, 1.0, cov)
            assert tr.update(d)
            if ref is None:
                ref = _Reference(d, cfg)
                continue
            ref.update(d)
            got = tr.tracks["o"]
            assert same_bits(got.kf.x, ref.kf.x) and same_bits(got.kf.P, ref.kf.P), (trial, k)
            assert same_bits(got.spread, ref.spread) and same_bits(got.vv_sum, ref.vv_sum), (trial, k)
            assert same_bits(got.corr_sum, ref.corr_sum), (trial, k)
            assert got.last_nis == ref.nis and got.t == ref.t, (trial, k)
            checked += 1
            spread_checked += ref.n >= 10 and bool(np.any(ref.spread != 0.0))
    assert checked == 40 * 119
    assert spread_checked > 3000  # the eigh branch, with a nonzero spread, is most of the checks


def test_spread_is_clipped_psd_and_initial_before_ten() -> None:
    eye = np.eye(2)
    # innovations smaller than P- + R: the raw estimate is negative definite, the spread zero
    vv, cs, s = tracker_kernels.spread_update(np.array([0.01, 0.0]), eye, 0.1 * eye, np.zeros((2, 2)),
                                              np.zeros((2, 2)), 1.0, True, 1.0)
    assert np.array_equal(s, np.zeros((2, 2)))
    np.testing.assert_allclose(cs, 1.1 * eye)
    np.testing.assert_allclose(vv, [[1e-4, 0.0], [0.0, 0.0]])
    # one large innovation along x: spread along x only, v v' - (P + R)
    _, _, s = tracker_kernels.spread_update(np.array([3.0, 0.0]), eye, 0.1 * eye, np.zeros((2, 2)),
                                            np.zeros((2, 2)), 1.0, True, 1.0)
    np.testing.assert_allclose(s, [[9.0 - 1.1, 0.0], [0.0, 0.0]], atol=1e-12)
    _, _, s = tracker_kernels.spread_update(np.array([3.0, 0.0]), eye, 0.1 * eye, np.zeros((2, 2)),
                                            np.zeros((2, 2)), 1.0, False, 0.7)
    assert np.array_equal(s, 0.7 * eye)
