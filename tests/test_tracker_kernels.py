"""core.tracking.kernels against their specifications: the static tracker's compiled update
against filterpy's KalmanFilter, the compiled predictions against the plain numpy form.

The reference below is the static model's update on filterpy's KalmanFilter predict and update
(F = H = I, measurement noise R + S) and the spread from the innovations in numpy. The
tracker is fed the same seeded detections, with repeats of a stamp and late detections among
them, and must agree with it, within rounding, after every one."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from smpc_offboard.contracts.types import Detection, TrackEstimate
from smpc_offboard.core.tracking import kernels as tracker_kernels
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig, predict_many

ROOT = Path(__file__).resolve().parents[1]
F64 = np.ndarray


def close(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-9, atol=1e-12))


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


def test_static_update_is_filterpys() -> None:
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
            assert close(got.kf.x, ref.kf.x) and close(got.kf.P, ref.kf.P), (trial, k)
            assert close(got.spread, ref.spread) and close(got.vv_sum, ref.vv_sum), (trial, k)
            assert close(got.corr_sum, ref.corr_sum), (trial, k)
            assert got.last_nis == pytest.approx(ref.nis, rel=1e-9) and got.t == ref.t, (trial, k)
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


def _reference_predict_many(ests: Sequence[TrackEstimate], t: float, stage_offsets_s: F64,
                            cfg: TrackerConfig) -> tuple[F64, F64]:
    """tracker.predict_many before tracker_kernels.predict_rows, in numpy."""
    tau = np.asarray(stage_offsets_s, dtype=float)
    k, n = len(ests), len(tau)
    m_all, c_all = np.empty((k, n, 2)), np.empty((k, n, 2, 2))
    eye = np.eye(2)
    for with_velocity in (False, True):
        rows = [i for i, e in enumerate(ests) if (e.velocity_enu_m_s is not None) == with_velocity]
        if not rows:
            continue
        grp = [ests[i] for i in rows]
        stamp = np.array([e.stamp for e in grp])
        h = np.maximum((t - stamp)[:, None] + tau[None, :], 0.0)     # time from the estimate to each stage
        pc = np.array([e.position_cov_m2 for e in grp])
        pos = np.array([e.position_enu_m for e in grp])
        if not with_velocity:
            m = np.repeat(pos[:, None, :], n, axis=1)
            c = pc[:, None] + (cfg.drift_m2_s * h)[:, :, None, None] * eye
        else:
            vel = np.array([e.velocity_enu_m_s for e in grp])
            ppv = np.array([e.position_velocity_cov_m2_s for e in grp])
            vc = np.array([e.velocity_cov_m2_s2 for e in grp])
            m = pos[:, None, :] + h[:, :, None] * vel[:, None, :]
            q = cfg.accel_noise_m_s2 ** 2
            growth = q * h ** 3 / 3
            mixed = [j for j, e in enumerate(grp) if e.model == "auto" and e.mode_probabilities]
            if mixed:
                mus = [dict(grp[j].mode_probabilities) for j in mixed]
                mu_cv = np.array([mu.get("constant_velocity", 1.0) for mu in mus])[:, None]
                mu_st = np.array([mu.get("static", 0.0) for mu in mus])[:, None]
                growth[mixed] = mu_cv * growth[mixed] + mu_st * cfg.drift_m2_s * h[mixed]
            c = (pc[:, None] + h[:, :, None, None] * (ppv + np.transpose(ppv, (0, 2, 1)))[:, None]
                 + (h * h)[:, :, None, None] * vc[:, None] + growth[:, :, None, None] * eye)
        unseen = np.maximum(t - np.array([e.seen for e in grp]), 0.0)
        late = np.flatnonzero(unseen > cfg.unobserved_grace_s)
        if len(late):
            c[late] = c[late] + (cfg.unobserved_growth_m2_s * (unseen[late, None] + tau[None, :]
                                                               - cfg.unobserved_grace_s))[:, :, None, None] * eye
        m_all[rows] = m
        c_all[rows] = 0.5 * (c + np.transpose(c, (0, 1, 3, 2)))
    return m_all, c_all


def _estimates(rng: np.random.Generator, k: int) -> list[TrackEstimate]:
    out = []
    for i in range(k):
        a = rng.normal(size=(2, 2)) * 0.3
        pc = a @ a.T + 0.01 * np.eye(2)
        stamp = 100.0 + rng.uniform(-0.5, 0.3)
        seen = stamp - (rng.uniform(0.0, 4.0) if i % 3 == 0 else 0.0)  # some unobserved past the grace
        kind = i % 4
        if kind == 0:
            out.append(TrackEstimate(f"s{i}", stamp, 1.0, rng.normal(size=2) * 10, pc, last_seen=seen))
            continue
        b = rng.normal(size=(2, 2)) * 0.1
        vc, xc = b @ b.T, rng.normal(size=(2, 2)) * 0.02
        modes = (("static", float(rng.random())), ("constant_velocity", 0.0)) if kind == 3 else ()
        if modes:
            modes = (modes[0], ("constant_velocity", 1.0 - modes[0][1]))
        out.append(TrackEstimate(f"v{i}", stamp, 2.0, rng.normal(size=2) * 10, pc,
                                 model="auto" if kind >= 2 else "constant_velocity",
                                 velocity_enu_m_s=rng.normal(size=2), velocity_cov_m2_s2=vc,
                                 position_velocity_cov_m2_s=xc, mode_probabilities=modes, last_seen=seen))
    return out


def test_predictions_are_the_numpy_ones() -> None:
    """predict_many (one compiled call) against its numpy form: held, moving, mixed (auto with
    modes), auto without modes, unobserved past the grace; stages before an estimate's stamp
    (h clipped at 0) among them."""
    rng = np.random.default_rng(20261219)
    cfg = TrackerConfig(drift_m2_s=0.01, accel_noise_m_s2=0.5, unobserved_grace_s=1.0, unobserved_growth_m2_s=0.2)
    compared = 0
    for trial in range(50):
        ests = _estimates(rng, 1 + trial % 9)
        offs = np.concatenate([[-0.4, 0.0], np.linspace(0.1, 3.0, 30)])
        t = 100.0 + rng.uniform(-0.2, 0.5)
        m, c = predict_many(ests, t, offs, cfg)
        m_ref, c_ref = _reference_predict_many(ests, t, offs, cfg)
        np.testing.assert_allclose(m, m_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c, c_ref, rtol=1e-12, atol=1e-14)
        compared += m.size + c.size
    assert compared == 46_080
