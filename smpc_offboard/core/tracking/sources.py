"""Where each obstacle's estimate comes from: the daemon's own tracker (detections) or a
tracker publisher's tracks (`smpc.obstacle.track/1`). Pure: no lock (the feed holds it), no
clock (times are passed in).

Per obstacle id, the rule (design.md, "Obstacles"):
- only detections: the daemon's tracker;
- only tracks: the latest track by stamp (an older stamp is counted `late` and dropped);
- both: the track while it is fresh (received within `track_stale_s`), else the tracker's
  estimate if its detections are fresher. The detections are still folded into the tracker
  (so that it can take over) and counted as `shadowed`; the switch is said once per change.

Received tracks obey the tracker's cap (`tracker.max_tracks`, the stalest goes, counted as
evicted) and its expiry (`tracker.max_age_s` unobserved).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from smpc_offboard.contracts.tomlconf import spec
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, TrackEstimate
from smpc_offboard.core.tracking.tracker import ObstacleTracker, predict_estimates

log = logging.getLogger(__name__)

Source = Literal["detections", "track"]


@dataclass(frozen=True)
class SourcesConfig:
    track_stale_s: float = spec(
        1.0, gt=0.0, doc="a track not received this long gives way to fresher detections of its id")
    preselect_factor: int = spec(
        3, ge=1, le=100, doc="the tick predicts at most this many times controller.max_obstacles obstacles, "
                             "the nearest (their reach over the horizon counted)")


@dataclass
class _Received:
    est: TrackEstimate
    received_mono: float


@dataclass
class SourceStats:
    tracks_received: int = 0
    tracks_accepted: int = 0
    tracks_late: int = 0
    tracks_evicted: int = 0
    tracks_expired: int = 0
    shadowed: Counter[str] = field(default_factory=Counter)  # messages of the source not used, by source
    switches: int = 0


class ObstacleSources:
    def __init__(self, tracker: ObstacleTracker, config: SourcesConfig | None = None) -> None:
        self.tracker = tracker
        self.cfg = config or SourcesConfig()
        self.received: dict[str, _Received] = {}
        self.detection_mono: dict[str, float] = {}   # last detection folded in, per id
        self.using: dict[str, Source] = {}           # ids seen from both sources: which is used
        self.stats = SourceStats()

    # --- input --------------------------------------------------------------------------
    def add_detection(self, d: Detection, now_mono: float) -> bool:
        ok = self.tracker.update(d)
        if ok:
            if len(self.detection_mono) >= 4 * self.tracker.cfg.max_tracks and d.obstacle_id not in self.detection_mono:
                self._prune_detection_ids()
            self.detection_mono[d.obstacle_id] = now_mono
            if d.obstacle_id in self.received and self._choose(d.obstacle_id, now_mono) == "track":
                self.stats.shadowed["detections"] += 1
        return ok

    def add_track(self, e: TrackEstimate, now_mono: float) -> bool:
        self.stats.tracks_received += 1
        old = self.received.get(e.obstacle_id)
        if old is not None and e.stamp <= old.est.stamp:
            self.stats.tracks_late += 1
            return False
        if old is None and len(self.received) >= self.tracker.cfg.max_tracks:
            stalest = min(self.received, key=lambda k: self.received[k].est.seen)
            del self.received[stalest]
            self.using.pop(stalest, None)
            self.stats.tracks_evicted += 1
        self.received[e.obstacle_id] = _Received(e, now_mono)
        self.stats.tracks_accepted += 1
        if e.obstacle_id in self.tracker.tracks and self._choose(e.obstacle_id, now_mono) == "detections":
            self.stats.shadowed["track"] += 1
        return True

    def _prune_detection_ids(self) -> None:
        live = set(self.tracker.tracks)
        self.detection_mono = {k: v for k, v in self.detection_mono.items() if k in live}

    # --- the rule -----------------------------------------------------------------------
    def _choose(self, oid: str, now_mono: float) -> Source:
        rec = self.received.get(oid)
        if rec is None:
            return "detections"
        if oid not in self.tracker.tracks:
            return "track"
        track_age = now_mono - rec.received_mono
        det_age = now_mono - self.detection_mono.get(oid, -np.inf)
        src: Source = "track" if track_age <= self.cfg.track_stale_s or track_age <= det_age else "detections"
        prev = self.using.get(oid)
        if prev != src:
            self.using[oid] = src
            if prev is not None:
                self.stats.switches += 1
            log.info("obstacle %s: both a track and detections; using the %s (the other counted as shadowed)",
                     oid, "track" if src == "track" else "detections")
        return src

    def source_of(self, oid: str, now_mono: float) -> Source:
        return self._choose(oid, now_mono)

    def expire(self, t: float) -> list[str]:
        gone = self.tracker.expire(t)
        old = [k for k, r in self.received.items() if t - r.est.seen > self.tracker.cfg.max_age_s]
        for i, k in enumerate(old):
            if i < 5:  # rate-limited
                log.warning("track %s (received) removed: not observed for %.1f s", k, t - self.received[k].est.seen)
            del self.received[k]
            self.stats.tracks_expired += 1
        if len(old) > 5:
            log.warning("... and %d more received tracks removed", len(old) - 5)
        for k in (*gone, *old):
            if k not in self.received and k not in self.tracker.tracks:
                self.using.pop(k, None)
                self.detection_mono.pop(k, None)
        return [*gone, *old]

    # --- output -------------------------------------------------------------------------
    def estimates(self, now_mono: float, near_enu_m: Sequence[float] | np.ndarray | None = None,
                  at_most: int | None = None, horizon_s: float = 0.0) -> list[tuple[Source, TrackEstimate]]:
        """One estimate per obstacle id, from the source the rule picks (copies); with
        near_enu_m and at_most, only the at_most that can come nearest over the horizon
        (`preselect`'s ranking, made on the raw filter states before any copy)."""
        cands: list[tuple[float, Source, Any]] = []   # (score, source, Track | TrackEstimate)
        p = None if near_enu_m is None else np.asarray(near_enu_m, float)[:2]
        for oid, tr in self.tracker.tracks.items():
            if self._choose(oid, now_mono) == "detections":
                score = 0.0
                if p is not None:
                    x, y, speed = self.tracker.position_speed(tr)
                    score = math.hypot(x - p[0], y - p[1]) - tr.radius_m - speed * horizon_s
                cands.append((score, "detections", tr))
        for oid, rec in self.received.items():
            if self._choose(oid, now_mono) == "track":
                cands.append((_score(rec.est, p, horizon_s) if p is not None else 0.0, "track", rec.est))
        if p is not None and at_most is not None and len(cands) > at_most:
            cands = sorted(cands, key=lambda c: c[0])[:at_most]
        return [(s, self.tracker.estimate(x) if s == "detections" else x) for _, s, x in cands]

    def count(self) -> int:
        return len(set(self.tracker.tracks) | set(self.received))

    def stats_dict(self) -> dict[str, object]:
        s = self.stats
        return {"tracks_received": s.tracks_received, "tracks_accepted": s.tracks_accepted,
                "tracks_late": s.tracks_late, "tracks_evicted": s.tracks_evicted, "tracks_expired": s.tracks_expired,
                "shadowed": dict(s.shadowed), "switches": s.switches,
                "from_tracks": sorted(k for k in self.received), "both": dict(self.using)}


def _score(e: TrackEstimate, p: np.ndarray, horizon_s: float) -> float:
    """Clearance now less how far the obstacle's velocity carries it in horizon_s."""
    reach = 0.0 if e.velocity_enu_m_s is None else math.hypot(*e.velocity_enu_m_s) * horizon_s
    return math.hypot(*(e.position_enu_m - p)) - e.radius_m - reach


def preselect(ests: Sequence[tuple[Source, TrackEstimate]], pos_enu_m: Sequence[float] | np.ndarray | None,
              k: int, horizon_s: float) -> list[tuple[Source, TrackEstimate]]:
    """The k estimates that can come nearest over the horizon: ranked by clearance now less
    how far the obstacle's velocity carries it in horizon_s (a cheap bound, no prediction)."""
    if pos_enu_m is None or len(ests) <= k:
        return list(ests)
    p = np.asarray(pos_enu_m, float)[:2]
    score = [_score(e, p, horizon_s) for _, e in ests]
    return [ests[i] for i in np.argsort(score, kind="stable")[:k]]


def predict(ests: Sequence[tuple[Source, TrackEstimate]], t: float, stage_offsets_s: np.ndarray,
            tracker: ObstacleTracker) -> list[ObstaclePrediction]:
    """The chosen estimates over the horizon (tracker.predict_estimate), tagged with their source."""
    return predict_estimates([e for _, e in ests], t, stage_offsets_s, tracker.cfg, [s for s, _ in ests])
