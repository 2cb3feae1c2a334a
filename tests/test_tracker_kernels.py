"""core.tracking.kernels against their specifications: the tracker's compiled updates against
filterpy (KalmanFilter, IMMEstimator), the compiled predictions against the plain numpy form.

The references below are the tracker's models on filterpy as tracker.py configured them
before tracker_kernels (the static model: KalmanFilter with F = H = I and measurement noise
R + S, the spread from the innovations in numpy; constant velocity: a 4-state KalmanFilter
with white-noise acceleration; auto: IMMEstimator over a static member, velocity held at
zero, and a constant-velocity member). The tracker is fed the same seeded detections, with
repeats of a stamp, late detections and long gaps among them, and must agree with them,
within rounding, after every one."""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.linalg import block_diag

from smpc_offboard.contracts.types import Detection, TrackEstimate
from smpc_offboard.core.tracking import kernels as tracker_kernels
from smpc_offboard.core.tracking.tracker import R_FLOOR_M2, ObstacleTracker, Track, TrackerConfig, predict_many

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
            return np.asarray(d.measurement_cov_m2, float) + R_FLOOR_M2 * np.eye(2)  # the tracker's floor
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
            assert close(got.x, ref.kf.x.ravel()) and close(got.p, ref.kf.P), (trial, k)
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


# --- the velocity models: constant velocity and auto (the IMM) on filterpy ------------------
_POS, _VEL = [0, 2], [1, 3]
_H4 = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])


def _static4_fq(dt: float, drift_m2_s: float) -> tuple[F64, F64]:
    """auto's static member in the 4-state layout: position random walk, velocity held at 0."""
    f1 = np.array([[1.0, 0.0], [0.0, 0.0]])
    q1 = np.diag([drift_m2_s * dt, 1e-9])
    return block_diag(f1, f1), block_diag(q1, q1)


def _cv_fq(dt: float, accel_noise_m_s2: float) -> tuple[F64, F64]:
    f1 = np.array([[1.0, dt], [0.0, 1.0]])
    q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=accel_noise_m_s2 ** 2, block_size=2)
    return block_diag(f1, f1), q


class _VelocityReference:
    """tracker.py's constant_velocity and auto updates before tracker_kernels, on filterpy's
    KalmanFilter and IMMEstimator (auto's spread from the static member's innovations in numpy)."""

    def __init__(self, d: Detection, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        r = self._r(d)
        self.t = d.stamp
        self.kf = self._cv_filter(d, r)
        self.imm: IMMEstimator | None = None
        self.vv_sum, self.corr_sum, self.n = np.zeros((2, 2)), np.zeros((2, 2)), 0
        self.spread = np.eye(2) * cfg.initial_spread_m2
        self.nis = math.nan
        if cfg.model == "auto":
            s0 = self.spread
            static, cv = self._cv_filter(d, r), self._cv_filter(d, r)
            static.P = block_diag(np.diag([r[0, 0] + s0[0, 0], 1e-9]), np.diag([r[1, 1] + s0[1, 1], 1e-9]))
            p_sw = cfg.imm_switch_probability
            trans = np.array([[1.0 - p_sw, p_sw], [p_sw, 1.0 - p_sw]])
            self.imm = IMMEstimator([static, cv], mu=np.array([0.5, 0.5]), M=trans)
            self.kf = static

    def _cv_filter(self, d: Detection, r: F64) -> KalmanFilter:
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x = np.array([[d.position_enu_m[0]], [0.0], [d.position_enu_m[1]], [0.0]])
        kf.H = _H4.copy()
        v0 = self.cfg.initial_speed_std_m_s ** 2
        kf.P = np.diag([r[0, 0], v0, r[1, 1], v0])
        kf.P[0, 2] = kf.P[2, 0] = r[0, 1]
        return kf

    def _r(self, d: Detection) -> F64:
        if d.measurement_cov_m2 is not None:
            return np.asarray(d.measurement_cov_m2, float) + R_FLOOR_M2 * np.eye(2)  # the tracker's floor
        return np.eye(2) * self.cfg.default_measurement_std_m ** 2

    @property
    def x(self) -> F64:
        return (self.imm.x if self.imm is not None else self.kf.x).ravel()

    @property
    def p(self) -> F64:
        return self.imm.P if self.imm is not None else self.kf.P

    def update(self, d: Detection) -> None:
        cfg, kf, imm, r = self.cfg, self.kf, self.imm, self._r(d)
        dt = d.stamp - self.t
        if dt > 0:
            if imm is not None:
                imm.filters[0].F, imm.filters[0].Q = _static4_fq(dt, cfg.drift_m2_s)
                imm.filters[1].F, imm.filters[1].Q = _cv_fq(dt, cfg.accel_noise_m_s2)
                imm.predict()
            else:
                kf.F, kf.Q = _cv_fq(dt, cfg.accel_noise_m_s2)
                kf.predict()
            self.t = d.stamp
        elif dt < 0:
            lag = -dt
            r = r + lag * lag * self.p[np.ix_(_VEL, _VEL)] + cfg.accel_noise_m_s2 ** 2 * lag ** 3 / 3 * np.eye(2)
        z = d.position_enu_m.reshape(2, 1)
        if imm is None:
            kf.update(z, R=r)
            self.nis = float(kf.mahalanobis) ** 2
            return
        nu = z.ravel() - (kf.H @ kf.x).ravel()
        w = max(1.0 / (self.n + 1), 1.0 / cfg.spread_window)
        self.n += 1
        self.vv_sum = (1 - w) * self.vv_sum + w * (nu[:, None] * nu[None, :])
        self.corr_sum = (1 - w) * self.corr_sum + w * (kf.P[np.ix_(_POS, _POS)] + r)
        if self.n >= 10:
            s = self.vv_sum - self.corr_sum
            s = 0.5 * (s + s.T)
            ev, evec = np.linalg.eigh(s)
            self.spread = (evec * np.maximum(ev, 0.0)) @ evec.T
        else:
            self.spread = np.eye(2) * cfg.initial_spread_m2
        imm.filters[0].R = r + self.spread
        imm.filters[1].R = r
        imm.update(z)
        self.nis = float(imm.filters[int(np.argmax(imm.mu))].mahalanobis) ** 2


def _truth(motion: str, rng: np.random.Generator) -> Iterator[tuple[float, F64]]:
    """(stamp, true position) of an obstacle, parked, redrawn about its centre (the paper's),
    crossing or turning: mostly 20 Hz; a stamp repeated, a late detection, a gap of 0.7 s or
    of 3 s now and then."""
    t, centre = 1.7e9 + rng.uniform(0, 10), rng.normal(size=2) * 20.0
    vel = rng.normal(size=2)
    vel *= rng.uniform(0.5, 2.0) / np.linalg.norm(vel)
    turn_rad_s = rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.8)
    t0, spread = t, np.diag(rng.uniform(0.1, 2.0, 2))
    while True:
        roll = rng.random()
        t += 0.05 if roll < 0.8 else 0.0 if roll < 0.87 else -0.03 if roll < 0.95 else 0.7 if roll < 0.99 else 3.0
        h = t - t0
        if motion == "parked":
            yield t, centre
        elif motion == "gaussian":
            yield t, rng.multivariate_normal(centre, spread)
        elif motion == "crossing":
            yield t, centre + h * vel
        else:  # a circle: speed |vel|, the velocity turning at turn_rad_s
            a = turn_rad_s * h
            rot = np.array([[math.sin(a), math.cos(a) - 1.0], [1.0 - math.cos(a), math.sin(a)]])
            yield t, centre + rot @ vel / turn_rad_s


def _check_velocity_track(got: Track, ref: _VelocityReference, where: tuple[object, ...]) -> None:
    assert close(got.x, ref.x) and close(got.p, ref.p), where
    assert got.last_nis == pytest.approx(ref.nis, rel=1e-9, abs=1e-12, nan_ok=True) and got.t == ref.t, where
    if ref.imm is not None:
        assert got.members_x is not None and got.members_p is not None and got.mu is not None
        for i, f in enumerate(ref.imm.filters):
            assert close(got.members_x[i], f.x.ravel()) and close(got.members_p[i], f.P), (where, i)
        assert close(got.mu, ref.imm.mu), where
        assert close(got.spread, ref.spread) and close(got.vv_sum, ref.vv_sum), where
        assert close(got.corr_sum, ref.corr_sum), where


@pytest.mark.parametrize("model", ["auto", "constant_velocity"])
def test_velocity_updates_are_filterpys(model: str) -> None:
    """Parked, redrawn (the paper's), crossing and turning obstacles, 10 trials each, 125
    detections a trial (default, diagonal and correlated measurement noise): the tracker's
    compiled update holds x, P (auto: the members', mu, the spread and its sums) and the NIS
    to filterpy's after every detection, the first one included."""
    rng = np.random.default_rng(20270127)
    cfg = TrackerConfig(model=model, spread_window=40)  # type: ignore[arg-type]
    checked, static_won, cv_won = 0, 0, 0
    for motion in ("parked", "gaussian", "crossing", "turning"):
        for trial in range(10):
            tr, ref = ObstacleTracker(cfg), None
            noise = rng.uniform(0.05, 0.3)
            for k, (t, pos) in zip(range(125), _truth(motion, rng)):
                a = rng.normal(size=(2, 2)) * 0.1
                cov = (None if trial % 3 == 0 else np.diag(rng.uniform(0.02, 0.08, 2)) if trial % 3 == 1
                       else a @ a.T + 0.01 * np.eye(2))
                d = Detection("o", t, pos + rng.normal(scale=noise, size=2), 1.0, cov)
                assert tr.update(d)
                if ref is None:
                    ref = _VelocityReference(d, cfg)
                else:
                    ref.update(d)
                _check_velocity_track(tr.tracks["o"], ref, (motion, trial, k))
                checked += 1
                if ref.imm is not None:
                    static_won += ref.imm.mu[0] > 0.9
                    cv_won += ref.imm.mu[1] > 0.9
    assert checked == 4 * 10 * 125
    if model == "auto":  # both members lead for long stretches: both branches of the mixing are exercised
        assert static_won > 800 and cv_won > 800, (static_won, cv_won)


def test_the_likelihood_floor_and_a_hard_switch() -> None:
    """A detection 1 km off a settled parked track: the constant-velocity member's likelihood
    underflows to 0 and filterpy floors it at sys.float_info.min (the static member's spread
    takes the jump in: its likelihood stays positive); the tracker stays equal to filterpy
    after it and while the obstacle moves on from there."""
    cfg = TrackerConfig(model="auto")
    tr, ref = ObstacleTracker(cfg), None
    cov = 0.04 * np.eye(2)
    for k in range(80):
        pos = np.array([3.0, 4.0]) if k < 40 else np.array([1003.0, 4.0]) + (k - 40) * np.array([0.05, 0.0])
        d = Detection("o", 1.7e9 + 0.05 * k, pos, 1.0, cov)
        tr.update(d)
        if ref is None:
            ref = _VelocityReference(d, cfg)
            continue
        ref.update(d)
        if k == 40:
            assert ref.imm is not None and ref.imm.likelihood[1] == np.finfo(float).tiny < ref.imm.likelihood[0]
        _check_velocity_track(tr.tracks["o"], ref, (k,))
    assert np.all(np.isfinite(tr.tracks["o"].mu))


def test_the_interval_matrices_are_filterpys() -> None:
    for dt in (0.05, 0.7, 3.0):
        for want, got in ((_cv_fq(dt, 0.3), tracker_kernels.cv_fq(dt, 0.09)),
                          (_static4_fq(dt, 0.002), tracker_kernels.static4_fq(dt, 0.002))):
            np.testing.assert_allclose(got[0], want[0], rtol=1e-15, atol=0.0)
            np.testing.assert_allclose(got[1], want[1], rtol=1e-12, atol=0.0)
    f, q = tracker_kernels.cv_fq(0.05, 0.09)
    np.testing.assert_array_equal(f, [[1, 0.05, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1]])
    # white-noise acceleration, PSD 0.09: [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis
    np.testing.assert_allclose(q[:2, :2], 0.09 * np.array([[0.05 ** 3 / 3, 0.05 ** 2 / 2], [0.05 ** 2 / 2, 0.05]]))
    np.testing.assert_allclose(np.diag(tracker_kernels.static4_fq(0.05, 0.002)[1]), [1e-4, 1e-9, 1e-4, 1e-9])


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
