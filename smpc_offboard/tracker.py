"""ObstacleTracker: a Kalman filter (filterpy) per obstacle; mean and covariance per stage.

Pure: no clock, no lock (the feed owns the lock); time is what the caller passes in.
What the SMPC needs is where an obstacle will be at each stage: the estimate's own
uncertainty plus the obstacle's random motion.

Models:
- `static`: a fixed, slowly drifting mean (random-walk process noise `drift_m2_s`) plus the
  obstacle's spread S around it, estimated online from the innovations
  (E[v v'] = P- + R + S, so S = <v v'> - P- - R, clipped PSD). The filter uses R + S as
  its measurement noise. Predicted position covariance: P + S + drift * dt, flat over the
  horizon — on the paper's gaussian model it converges to the true covariance untold.
- `constant_velocity`: state [x, vx, y, vy] with white-noise acceleration (PSD
  `accel_noise_m_s2`^2); the covariance grows with prediction time.

Tracks start at the first valid detection, keep predicting with growing covariance while
unobserved (after `unobserved_grace_s`), and are removed after `max_age_s` without
detections, with a warning.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray
from scipy.linalg import block_diag

from .tomlconf import spec
from .types import Detection, ObstaclePrediction

F64 = NDArray[np.float64]
log = logging.getLogger("smpc_offboard.tracker")


@dataclass(frozen=True)
class TrackerConfig:
    model: Literal["static", "constant_velocity"] = spec("static")
    default_measurement_std_m: float = spec(0.2, gt=0.0, doc="when a detection carries no covariance")
    drift_m2_s: float = spec(0.002, ge=0.0, doc="static: random walk of the mean")
    unobserved_growth_m2_s: float = spec(0.5, ge=0.0, doc="extra variance per second while unobserved")
    spread_window: int = spec(1000, ge=10, doc="static: innovations averaged for the spread")
    initial_spread_m2: float = spec(1.0, ge=0.0, doc="static: spread assumed before enough data")
    accel_noise_m_s2: float = spec(0.3, ge=0.0, doc="constant_velocity: white-noise acceleration std")
    initial_speed_std_m_s: float = spec(2.0, gt=0.0)
    unobserved_grace_s: float = spec(
        1.0, ge=0.0, doc="unobserved this long (a missed detection or two) before the prediction widens")
    max_age_s: float = spec(30.0, gt=0.0, doc="remove a track unobserved this long (with a warning)")
    max_lateness_s: float = spec(1.0, ge=0.0, doc="older detections are rejected")
    max_tracks: int = spec(64, ge=1, le=10000, doc="live tracks at most: a new id beyond it takes the stalest's place")


@dataclass
class Track:
    obstacle_id: str
    radius_m: float
    kf: KalmanFilter
    t: float                  # time of the filter state
    last_seen: float
    created: float
    updates: int = 0
    spread: F64 = field(default_factory=lambda: np.eye(2))
    vv_sum: F64 = field(default_factory=lambda: np.zeros((2, 2)))
    corr_sum: F64 = field(default_factory=lambda: np.zeros((2, 2)))
    n_innov: int = 0
    last_nis: float = float("nan")


class ObstacleTracker:
    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.cfg = config or TrackerConfig()
        self.tracks: dict[str, Track] = {}
        self.rejected_late = 0
        self.removed_count = 0
        self.evicted = 0  # tracks dropped for a new id at max_tracks
        self.removed: deque[str] = deque(maxlen=100)  # the latest removed ids

    # --- filter construction ------------------------------------------------------------
    def _new_track(self, d: Detection) -> Track:
        cfg = self.cfg
        r = self._r(d)
        if cfg.model == "static":
            kf = KalmanFilter(dim_x=2, dim_z=2)
            kf.x = d.position_enu_m.copy().reshape(2, 1)
            kf.F = np.eye(2)
            kf.H = np.eye(2)
            s0 = np.eye(2) * cfg.initial_spread_m2
            kf.P = r + s0
            tr = Track(d.obstacle_id, d.radius_m, kf, d.stamp, d.stamp, d.stamp, spread=s0)
        else:
            kf = KalmanFilter(dim_x=4, dim_z=2)
            kf.x = np.array([[d.position_enu_m[0]], [0.0], [d.position_enu_m[1]], [0.0]])
            kf.H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
            v0 = cfg.initial_speed_std_m_s ** 2
            kf.P = np.diag([r[0, 0], v0, r[1, 1], v0])
            kf.P[0, 2] = kf.P[2, 0] = r[0, 1]
            tr = Track(d.obstacle_id, d.radius_m, kf, d.stamp, d.stamp, d.stamp, spread=np.zeros((2, 2)))
        tr.updates = 1
        return tr

    def _r(self, d: Detection) -> F64:
        if d.measurement_cov_m2 is not None:
            return np.asarray(d.measurement_cov_m2, float).copy()
        return np.eye(2) * self.cfg.default_measurement_std_m ** 2

    def _fq(self, dt: float) -> tuple[F64, F64]:
        """Transition and process noise over dt for the configured model."""
        if self.cfg.model == "static":
            return np.eye(2), np.eye(2) * self.cfg.drift_m2_s * dt
        # state [x, vx, y, vy]: constant velocity per axis, white-noise acceleration
        f1 = np.array([[1.0, dt], [0.0, 1.0]])
        q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=self.cfg.accel_noise_m_s2 ** 2, block_size=2)
        return block_diag(f1, f1), np.asarray(q)

    # --- updates ------------------------------------------------------------------------
    def update(self, d: Detection) -> bool:
        """Fold one detection in. Returns False if rejected (older than max_lateness_s)."""
        tr = self.tracks.get(d.obstacle_id)
        if tr is None:
            if len(self.tracks) >= self.cfg.max_tracks:  # bounded work per tick, whatever arrives
                stalest = min(self.tracks, key=lambda k: self.tracks[k].last_seen)
                del self.tracks[stalest]
                self.evicted += 1
            self.tracks[d.obstacle_id] = self._new_track(d)
            return True
        cfg = self.cfg
        r = self._r(d)
        dt = d.stamp - tr.t
        if dt < -cfg.max_lateness_s:
            self.rejected_late += 1
            return False
        kf = tr.kf
        if dt > 0:
            kf.F, kf.Q = self._fq(dt)
            kf.predict()
            tr.t = d.stamp
        elif dt < 0 and cfg.model == "constant_velocity":
            # late detection: use it at the filter's time, its noise inflated by the motion
            # over the lag (position uncertainty of a lagged measurement).
            lag = -dt
            pv = kf.P[[1, 3]][:, [1, 3]]
            r = r + lag * lag * pv + cfg.accel_noise_m_s2 ** 2 * lag ** 3 / 3 * np.eye(2)
        tr.radius_m = d.radius_m
        z = d.position_enu_m.reshape(2, 1)
        if cfg.model == "static":
            p_prior = kf.P.copy()
            nu = (z - kf.x).ravel()
            # spread: windowed average of innovation outer products, minus P- and R
            w = max(1.0 / (tr.n_innov + 1), 1.0 / cfg.spread_window)
            tr.vv_sum = (1 - w) * tr.vv_sum + w * np.outer(nu, nu)
            tr.corr_sum = (1 - w) * tr.corr_sum + w * (p_prior + r)
            tr.n_innov += 1
            if tr.n_innov >= 10:
                s = tr.vv_sum - tr.corr_sum
                s = 0.5 * (s + s.T)
                ev, evec = np.linalg.eigh(s)
                tr.spread = (evec * np.maximum(ev, 0.0)) @ evec.T
            else:
                tr.spread = np.eye(2) * cfg.initial_spread_m2
            r_eff = r + tr.spread
        else:
            r_eff = r
        kf.update(z, R=r_eff)
        tr.last_nis = float(kf.mahalanobis) ** 2  # normalized innovation squared, y' S^-1 y (filterpy's S, y)
        tr.last_seen = max(tr.last_seen, d.stamp)
        tr.updates += 1
        return True

    def expire(self, t: float) -> list[str]:
        """Remove tracks unobserved for max_age_s; returns their ids (each logged)."""
        gone = [k for k, tr in self.tracks.items() if t - tr.last_seen > self.cfg.max_age_s]
        for k in gone:
            log.warning("track %s removed: no detection for %.1f s", k, t - self.tracks[k].last_seen)
            del self.tracks[k]
            self.removed.append(k)
            self.removed_count += 1
        return gone

    # --- predictions --------------------------------------------------------------------
    def predict(self, t: float, stage_offsets_s: F64) -> list[ObstaclePrediction]:
        """Mean and covariance of every tracked obstacle at t + each offset (vectorized)."""
        tau = np.asarray(stage_offsets_s, dtype=float)
        out = []
        for tr in self.tracks.values():
            means, covs = self._predict_track(tr, t, tau)
            out.append(ObstaclePrediction(tr.obstacle_id, tr.radius_m, means, covs))
        return out

    def _predict_track(self, tr: Track, t: float, tau: F64) -> tuple[F64, F64]:
        cfg = self.cfg
        kf = tr.kf
        h = np.maximum(t - tr.t + tau, 0.0)           # time from the filter state to each stage
        unseen = max(t - tr.last_seen, 0.0)
        if cfg.model == "static":
            m = np.broadcast_to(kf.x.ravel(), (len(tau), 2)).copy()
            base = kf.P + tr.spread
            c = base[None] + (cfg.drift_m2_s * h)[:, None, None] * np.eye(2)
        else:
            x = kf.x.ravel()
            q = cfg.accel_noise_m_s2 ** 2
            m = np.stack([x[0] + x[1] * h, x[2] + x[3] * h], axis=1)
            p = kf.P
            # F(h) P F(h)' + Q(h), position block only, for all h at once
            idx_p, idx_v = [0, 2], [1, 3]
            ppp, ppv, pvv = p[np.ix_(idx_p, idx_p)], p[np.ix_(idx_p, idx_v)], p[np.ix_(idx_v, idx_v)]
            c = (ppp[None] + h[:, None, None] * (ppv + ppv.T)[None] + (h * h)[:, None, None] * pvv[None]
                 + (q * h ** 3 / 3)[:, None, None] * np.eye(2))
        # a silent sensor widens the prediction once the grace has passed:
        #   C(tau) += g (unseen + tau - grace) I   for unseen > grace, g = unobserved_growth_m2_s
        if unseen > cfg.unobserved_grace_s:
            c = c + (cfg.unobserved_growth_m2_s * (unseen + tau - cfg.unobserved_grace_s))[:, None, None] * np.eye(2)
        c = 0.5 * (c + np.transpose(c, (0, 2, 1)))
        return m, c

    def snapshot(self, t: float) -> list[tuple[str, float, F64, F64]]:
        """(id, radius, mean now, position covariance now) per track, for publishing."""
        out = []
        for tr in self.tracks.values():
            m, c = self._predict_track(tr, t, np.zeros(1))
            out.append((tr.obstacle_id, tr.radius_m, m[0], c[0]))
        return out
