"""ObstacleTracker: a Kalman filter per obstacle; mean and covariance per stage.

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
- `auto`: an interacting multiple model (IMM) mixing the two (the static one as a 4-state
  filter whose velocity is held at zero), with `imm_switch_probability` per detection; a
  parked obstacle and a crossing one are each predicted by the model that explains their
  detections.

Each model's update for one detection is one compiled call (core/tracking/kernels.py:
static_update, cv_update, imm_update) on the track's plain arrays; their specification is
filterpy's KalmanFilter and IMMEstimator configured as the docstrings say, which
tests/test_tracker_kernels.py holds them to after every one of thousands of detections.

Every track is read out as a `TrackEstimate` (types.py, the track payload's content) and
predicted over the horizon from it by `predict_many` (`predict_estimate` for one), the one
home of the prediction: the daemon predicts the tracks it receives from a tracker publisher
the same way.

Tracks start at the first valid detection, keep predicting with growing covariance while
unobserved (after `unobserved_grace_s`), and are removed after `max_age_s` without
detections, with a warning.
"""

from __future__ import annotations

import functools
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.tomlconf import spec
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, TrackEstimate
from smpc_offboard.core.tracking import kernels as tracker_kernels

F64 = NDArray[np.float64]
log = logging.getLogger(__name__)

# state order of the velocity models: [x, vx, y, vy]; positions and velocities by stride (views)
_POS, _VEL = slice(0, None, 2), slice(1, None, 2)


R_FLOOR_M2 = 1e-6


@dataclass(frozen=True)
class TrackerConfig:
    model: Literal["static", "constant_velocity", "auto"] = spec(
        "auto", doc="auto (default): an IMM of a parked and a constant-velocity obstacle, each predicted by the model "
                    "that explains its detections; static: parked with a spread; constant_velocity")
    default_measurement_std_m: float = spec(0.2, gt=0.0, doc="when a detection carries no covariance")
    drift_m2_s: float = spec(0.002, ge=0.0, doc="static: random walk of the mean")
    unobserved_growth_m2_s: float = spec(0.5, ge=0.0, doc="extra variance per second while unobserved")
    spread_window: int = spec(1000, ge=10, doc="static: innovations averaged for the spread")
    initial_spread_m2: float = spec(1.0, ge=0.0, doc="static: spread assumed before enough data")
    accel_noise_m_s2: float = spec(0.3, ge=0.0, doc="constant_velocity: white-noise acceleration std")
    initial_speed_std_m_s: float = spec(2.0, gt=0.0)
    imm_switch_probability: float = spec(
        0.005, gt=0.0, lt=0.5, doc="auto: probability per detection that the obstacle changes model")
    unobserved_grace_s: float = spec(
        1.0, ge=0.0, doc="unobserved this long (a missed detection or two) before the prediction widens")
    max_age_s: float = spec(30.0, gt=0.0, doc="remove a track unobserved this long (with a warning)")
    max_lateness_s: float = spec(1.0, ge=0.0, doc="older detections are rejected")
    max_tracks: int = spec(64, ge=1, le=10000, doc="live tracks at most: a new id beyond it takes the stalest's place")


@dataclass
class Track:
    obstacle_id: str
    radius_m: float
    x: F64                    # the state: static [x, y]; the velocity models [x, vx, y, vy] (auto: the mixture)
    p: F64                    # its covariance
    t: float                  # time of the filter state
    last_seen: float
    created: float
    updates: int = 0
    spread: F64 = field(default_factory=lambda: np.eye(2))
    vv_sum: F64 = field(default_factory=lambda: np.zeros((2, 2)))
    corr_sum: F64 = field(default_factory=lambda: np.zeros((2, 2)))
    n_innov: int = 0
    last_nis: float = float("nan")  # normalized innovation squared y' S^-1 y (auto: the likelier member's)
    # auto: the members (static, constant velocity): states (2, 4), covariances (2, 4, 4), probabilities
    members_x: F64 | None = None
    members_p: F64 | None = None
    mu: F64 | None = None
    estimate: TrackEstimate | None = None  # the read-out of the filter as it is (None: to be made)


def _cv_estimate(oid: str, stamp: float, last_seen: float, radius_m: float, x: F64, p: F64, model: str,
                 extra_pos_cov: F64 | None = None, modes: tuple[tuple[str, float], ...] = ()) -> TrackEstimate:
    x = np.asarray(x, float).ravel()
    pc = p[_POS, _POS] + (0.0 if extra_pos_cov is None else extra_pos_cov)
    return TrackEstimate(oid, stamp, radius_m, x[_POS], 0.5 * (pc + pc.T), model=model, velocity_enu_m_s=x[_VEL],
                         velocity_cov_m2_s2=p[_VEL, _VEL], position_velocity_cov_m2_s=p[_POS, _VEL],
                         mode_probabilities=modes, last_seen=last_seen)


def predict_estimate(est: TrackEstimate, t: float, stage_offsets_s: F64, cfg: TrackerConfig) -> tuple[F64, F64]:
    """Mean and covariance of the obstacle at t + each offset, from its estimate at est.stamp.

    No velocity: held, the covariance growing by the drift, C(h) = C + drift h I. With one:
    carried at constant velocity, C(h) = Cpp + h (Cpv + Cpv') + h^2 Cvv + q h^3/3 I with the
    white-noise acceleration's q; for `auto` the growth is the models' mixture,
    (mu_cv q h^3/3 + mu_static drift h) I (moment matching at the stamp). A silent sensor then
    widens it once the grace has passed: C += g (unseen + tau - grace) I.
    """
    m, c = predict_many([est], t, stage_offsets_s, cfg)
    return m[0], c[0]


# an estimate as tracker_kernels.predict_rows reads it: stamp, last seen, position (2), its
# covariance (4), velocity (2), E[dp dv'] (4), the velocity's covariance (4) (zeros without a
# velocity), has a velocity, mixed (auto with mode probabilities), mu_cv, mu_st
_ROW = 22


@functools.lru_cache(maxsize=1024)  # estimates are immutable and hashed by identity; a track's lives per update
def _row(e: TrackEstimate) -> F64:
    row = np.zeros(_ROW)
    row[0], row[1], row[20] = e.stamp, e.seen, 1.0
    row[2:4], row[4:8] = e.position_enu_m, e.position_cov_m2.ravel()
    if e.velocity_enu_m_s is not None:
        assert e.position_velocity_cov_m2_s is not None and e.velocity_cov_m2_s2 is not None
        row[8:10], row[10:14] = e.velocity_enu_m_s, e.position_velocity_cov_m2_s.ravel()
        row[14:18], row[18] = e.velocity_cov_m2_s2.ravel(), 1.0
        if e.model == "auto" and e.mode_probabilities:
            mu = dict(e.mode_probabilities)
            row[19:22] = 1.0, mu.get("constant_velocity", 1.0), mu.get("static", 0.0)
    row.setflags(write=False)
    return row


def predict_many(ests: Sequence[TrackEstimate], t: float, stage_offsets_s: F64,
                 cfg: TrackerConfig) -> tuple[F64, F64]:
    """predict_estimate for K estimates at once, (K, N, 2) and (K, N, 2, 2): the same
    operations element by element (it runs every tick for every track), in one compiled call
    (tracker_kernels.predict_rows) on the estimates' rows (each made once)."""
    tau = np.asarray(stage_offsets_s, dtype=float)
    if not ests:
        return np.empty((0, len(tau), 2)), np.empty((0, len(tau), 2, 2))
    rows = np.array([_row(e) for e in ests])
    return tracker_kernels.predict_rows(float(t), tau, rows, cfg.drift_m2_s, cfg.accel_noise_m_s2 ** 2,
                                        cfg.unobserved_grace_s, cfg.unobserved_growth_m2_s)


def predict_estimates(ests: Sequence[TrackEstimate], t: float, stage_offsets_s: F64,
                      cfg: TrackerConfig, sources: Sequence[str] | None = None) -> list[ObstaclePrediction]:
    m, c = predict_many(ests, t, stage_offsets_s, cfg)
    return ObstaclePrediction.many([e.obstacle_id for e in ests], [e.radius_m for e in ests], m, c,
                                   sources if sources else ["detections"] * len(ests),
                                   [e.mode_probabilities for e in ests])


class ObstacleTracker:
    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.cfg = config or TrackerConfig()
        self.tracks: dict[str, Track] = {}
        self.rejected_late = 0
        self.removed_count = 0
        self.evicted = 0  # tracks dropped for a new id at max_tracks
        self.removed: deque[str] = deque(maxlen=100)  # the latest removed ids
        p_sw = self.cfg.imm_switch_probability  # auto: the members' switching matrix M
        self._switching = np.array([[1.0 - p_sw, p_sw], [p_sw, 1.0 - p_sw]])

    # --- filter construction ------------------------------------------------------------
    def _new_track(self, d: Detection) -> Track:
        cfg = self.cfg
        r = self._r(d)
        if cfg.model == "static":
            s0 = np.eye(2) * cfg.initial_spread_m2
            tr = Track(d.obstacle_id, d.radius_m, d.position_enu_m.copy(), r + s0, d.stamp, d.stamp, d.stamp, spread=s0)
        elif cfg.model == "constant_velocity":
            tr = Track(d.obstacle_id, d.radius_m, self._cv_x0(d), self._cv_p0(r), d.stamp, d.stamp, d.stamp,
                       spread=np.zeros((2, 2)))
        else:
            s0 = np.eye(2) * cfg.initial_spread_m2
            p_static = np.diag([r[0, 0] + s0[0, 0], 1e-9, r[1, 1] + s0[1, 1], 1e-9])
            xs, ps = np.array([self._cv_x0(d), self._cv_x0(d)]), np.array([p_static, self._cv_p0(r)])
            mu = np.array([0.5, 0.5])
            x, p = tracker_kernels.mixture(xs, ps, mu)
            tr = Track(d.obstacle_id, d.radius_m, x, p, d.stamp, d.stamp, d.stamp, spread=s0, members_x=xs,
                       members_p=ps, mu=mu)
        tr.updates = 1
        return tr

    @staticmethod
    def _cv_x0(d: Detection) -> F64:
        return np.array([d.position_enu_m[0], 0.0, d.position_enu_m[1], 0.0])

    def _cv_p0(self, r: F64) -> F64:
        v0 = self.cfg.initial_speed_std_m_s ** 2
        p = np.diag([r[0, 0], v0, r[1, 1], v0])
        p[0, 2] = p[2, 0] = r[0, 1]
        return p

    def _r(self, d: Detection) -> F64:
        if d.measurement_cov_m2 is not None:
            # a detector may claim an exact position (a zero covariance is valid on the wire): 1 mm
            # floors it, else two such detections at one stamp leave the filter a singular innovation
            return np.asarray(d.measurement_cov_m2, float) + R_FLOOR_M2 * np.eye(2)
        return np.eye(2) * self.cfg.default_measurement_std_m ** 2

    # --- updates ------------------------------------------------------------------------
    def update(self, d: Detection) -> bool:
        """Fold one detection in. Returns False if rejected (older than max_lateness_s).

        A detection newer than the state predicts it to the detection's stamp; one with the
        same stamp is fused at it; a late one (within max_lateness_s) is used at the state's
        time, its noise inflated by the motion over the lag (velocity models)."""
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
        tr.estimate = None  # the filter changes below
        if cfg.model == "constant_velocity":
            tr.x, tr.p, tr.last_nis = tracker_kernels.cv_update(tr.x, tr.p, d.position_enu_m, r, dt,
                                                                cfg.accel_noise_m_s2 ** 2)
        else:
            # the static model's and auto's static member's spread (its measurement noise R + S)
            w = max(1.0 / (tr.n_innov + 1), 1.0 / cfg.spread_window)
            tr.n_innov += 1
            if cfg.model == "static":
                tr.x, tr.p, tr.vv_sum, tr.corr_sum, tr.spread, tr.last_nis = tracker_kernels.static_update(
                    tr.x, tr.p, d.position_enu_m, r, cfg.drift_m2_s * dt, dt > 0, tr.vv_sum, tr.corr_sum, w,
                    tr.n_innov >= 10, cfg.initial_spread_m2)
            else:
                assert tr.members_x is not None and tr.members_p is not None and tr.mu is not None
                (tr.members_x, tr.members_p, tr.mu, tr.x, tr.p, tr.vv_sum, tr.corr_sum, tr.spread,
                 tr.last_nis) = tracker_kernels.imm_update(
                    tr.members_x, tr.members_p, tr.mu, self._switching, tr.p, d.position_enu_m, r, dt,
                    cfg.drift_m2_s, cfg.accel_noise_m_s2 ** 2, tr.vv_sum, tr.corr_sum, w, tr.n_innov >= 10,
                    cfg.initial_spread_m2)
        if dt > 0:
            tr.t = d.stamp
        tr.radius_m = d.radius_m
        tr.last_seen = max(tr.last_seen, d.stamp)
        tr.updates += 1
        return True

    def expire(self, t: float) -> list[str]:
        """Remove tracks unobserved for max_age_s; returns their ids (each logged)."""
        gone = [k for k, tr in self.tracks.items() if t - tr.last_seen > self.cfg.max_age_s]
        for i, k in enumerate(gone):
            if i < 5:  # rate-limited: a flood of ids expires together
                log.warning("track %s removed: no detection for %.1f s", k, t - self.tracks[k].last_seen)
            del self.tracks[k]
            self.removed.append(k)
            self.removed_count += 1
        if len(gone) > 5:
            log.warning("... and %d more tracks removed (%d in all so far)", len(gone) - 5, self.removed_count)
        return gone

    # --- read-outs ------------------------------------------------------------------------
    def estimate(self, tr: Track) -> TrackEstimate:
        """The track at its filter time, as a TrackEstimate (a copy: safe outside a lock); made
        once per update (it is read every control tick, the filter changes per detection)."""
        if tr.estimate is None:
            tr.estimate = self._read_out(tr)
        return tr.estimate

    def _read_out(self, tr: Track) -> TrackEstimate:
        cfg = self.cfg
        if cfg.model == "static":
            return TrackEstimate(tr.obstacle_id, tr.t, tr.radius_m, tr.x, tr.p + tr.spread, model="static",
                                 last_seen=tr.last_seen)
        if cfg.model == "constant_velocity":
            return _cv_estimate(tr.obstacle_id, tr.t, tr.last_seen, tr.radius_m, tr.x, tr.p, "constant_velocity")
        assert tr.mu is not None
        modes = (("static", float(tr.mu[0])), ("constant_velocity", float(tr.mu[1])))
        return _cv_estimate(tr.obstacle_id, tr.t, tr.last_seen, tr.radius_m, tr.x, tr.p, "auto",
                            extra_pos_cov=tr.mu[0] * tr.spread, modes=modes)

    def position_speed(self, tr: Track) -> tuple[float, float, float]:
        """The track's mean position and speed now, cheaply (for ranking, no copy)."""
        x = tr.x
        if self.cfg.model == "static":
            return float(x[0]), float(x[1]), 0.0
        return float(x[0]), float(x[2]), math.hypot(float(x[1]), float(x[3]))

    def estimates(self) -> list[TrackEstimate]:
        return [self.estimate(tr) for tr in self.tracks.values()]

    def predict(self, t: float, stage_offsets_s: F64) -> list[ObstaclePrediction]:
        """Mean and covariance of every tracked obstacle at t + each offset."""
        return predict_estimates(self.estimates(), t, stage_offsets_s, self.cfg)

    def snapshot(self, t: float) -> list[tuple[str, float, F64, F64]]:
        """(id, radius, mean now, position covariance now) per track, for publishing."""
        ests = self.estimates()
        m, c = predict_many(ests, t, np.zeros(1), self.cfg)
        return [(e.obstacle_id, e.radius_m, m[i, 0], c[i, 0]) for i, e in enumerate(ests)]
