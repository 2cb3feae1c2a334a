"""Zenoh transport: session config, the obstacle feed, the daemon's publishers. Thin.

Default config (design.md): loopback only, multicast and gossip scouting off; the daemon is
a peer listening on tcp/127.0.0.1:7447, publishers and observers are clients connecting
there. A zenoh JSON5 file (`--zenoh-config`) replaces the default entirely (router, TLS,
access control).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, TrackEstimate
from smpc_offboard.core.tracking import sources as src
from smpc_offboard.core.tracking.sources import ObstacleSources, SourcesConfig
from smpc_offboard.core.tracking.tracker import ObstacleTracker, predict_many

log = logging.getLogger(__name__)
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def make_config(mode: str, *, listen: list[str] | None = None, connect: list[str] | None = None,
                file: str | Path | None = None, connect_timeout_s: float | None = None) -> zenoh.Config:
    """A zenoh Config: the loopback default, or the given JSON5 file."""
    if file is not None:
        return zenoh.Config.from_file(str(file))
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if connect_timeout_s is not None:
        c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_s * 1000)))
    return c


@dataclass
class FeedStats:
    received: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    late: int = 0
    last_stamp: dict[str, float] = field(default_factory=dict)
    last_receive_mono: float = 0.0
    last_accept_mono: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "accepted": self.accepted, "rejected": dict(self.rejected),
                "late": self.late, "ids": len(self.last_stamp)}


@dataclass(frozen=True)
class FeedChecks:
    """What a payload must pass before it reaches the tracker: the wire's decode and checks,
    the plausibility rules, its key's id. Pure (no session, no tracker), so the ROS 2 bridge's
    own process (io/ros2/child.py) runs the very checks the feed runs."""

    limits: wire.Plausibility = field(default_factory=wire.Plausibility)
    box: tuple[tuple[float, ...], tuple[float, ...]] | None = None   # the environment box (its margin in limits)
    anchor_lla: tuple[float, float, float] | None = None             # places "wgs84" detections in the world

    def check(self, key: str, payload: bytes, now_wall: float,
              reject: Callable[[str, str], None]) -> Detection | TrackEstimate | None:
        """The payload decoded and checked, a detection or a track by its key; None (and
        `reject(cause, detail)` called) when it fails."""
        is_track = key.endswith("/track")

        def decode() -> Detection | TrackEstimate:
            d: Detection | TrackEstimate = (wire.decode_track(payload) if is_track
                                            else wire.decode_detection(payload, self.anchor_lla))
            wire.check_plausible(d, self.limits, now_wall, self.box)
            return d

        d = wire.decoded(decode, reject)
        if d is None:
            return None
        parts = key.split("/")
        if len(parts) >= 3 and parts[-2] != d.obstacle_id:
            reject("id", f"key {key} does not match id {d.obstacle_id}")
            return None
        return d


class ObstacleFeed:
    """Subscribes to <prefix>/obstacles/*/detection and <prefix>/obstacles/*/track, validates,
    and hands them to the obstacle sources (the tracker, or a publisher's tracks) under a lock.

    Runs on zenoh's threads; a malformed payload is counted by cause and logged once per
    cause, never raised. `clock` gives the monotonic receive time (for staleness). The lock
    covers only copying the estimates out: the prediction over the horizon runs outside it,
    for the obstacles the controller may use.
    """

    def __init__(self, session: zenoh.Session, tracker: ObstacleTracker, prefix: str = "smpc",
                 clock: Callable[[], float] | None = None,
                 anchor_lla: tuple[float, float, float] | None = None, gate: Any = None,
                 limits: wire.Plausibility | None = None,
                 box: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
                 wall_clock: Callable[[], float] | None = None, sources: SourcesConfig | None = None) -> None:
        self.checks = FeedChecks(limits or wire.Plausibility(), box, anchor_lla)
        self._wall = wall_clock or time.time
        self.gate = gate  # the control tick's priority (gate.TickGate): wait while a tick runs
        self.session = session
        self.tracker = tracker
        self.sources = ObstacleSources(tracker, sources)
        self.prefix = prefix
        self.lock = threading.Lock()
        self.stats = FeedStats()
        self._logged: set[str] = set()
        self._sub: Any = None
        self._track_sub: Any = None
        self._truth_sub: Any = None
        self._clock = clock or time.monotonic
        # the simulation's true obstacle positions, for the log and the viewer only: never
        # given to the tracker or the controller
        self.truth: dict[str, tuple[tuple[float, float], float]] = {}

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(f"{self.prefix}/obstacles/*/detection", self._on_sample)
        self._track_sub = self.session.declare_subscriber(f"{self.prefix}/obstacles/*/track", self._on_sample)
        self._truth_sub = self.session.declare_subscriber(f"{self.prefix}/obstacles/*/truth", self._on_truth)

    def stop(self) -> None:
        for sub in (self._sub, self._track_sub, self._truth_sub):
            if sub is not None:
                sub.undeclare()
        self._sub = self._track_sub = self._truth_sub = None

    def _on_truth(self, sample: Any) -> None:
        if self.gate is not None:
            self.gate.wait_idle()
        try:
            tr = wire.decode_truth(sample.payload.to_bytes())
        except Exception:  # truth is for looking only: a bad one is dropped
            return
        with self.lock:
            if tr.obstacle_id in self.truth or len(self.truth) < 1000:
                self.truth[tr.obstacle_id] = (tr.position_enu_m, tr.radius_m)

    def _on_sample(self, sample: Any) -> None:
        if self.gate is not None:
            self.gate.wait_idle()
        try:
            payload = sample.payload.to_bytes()
            key = str(sample.key_expr)
        except Exception:  # a sample we cannot even read
            self._reject("payload", "unreadable sample")
            return
        self.handle(key, payload)

    def handle(self, key: str, payload: bytes) -> bool:
        """Decode and apply one payload, a detection or a track by its key (also the entry
        point of logic tests)."""
        with self.lock:
            self.stats.received += 1
            self.stats.last_receive_mono = self._clock()
        d = self.checks.check(key, payload, self._wall(), self._reject)
        return d is not None and self._apply(d)

    def add_checked(self, d: Detection | TrackEstimate) -> bool:
        """One that passed `FeedChecks.check` elsewhere (the ROS 2 bridge's process), applied."""
        with self.lock:
            self.stats.received += 1
            self.stats.last_receive_mono = self._clock()
        return self._apply(d)

    def _apply(self, d: Detection | TrackEstimate) -> bool:
        with self.lock:
            now = self._clock()
            ok = self.sources.add_track(d, now) if isinstance(d, TrackEstimate) else self.sources.add_detection(d, now)
            if ok:
                self.stats.accepted += 1
                self.stats.last_accept_mono = now
                stamps = self.stats.last_stamp
                if d.obstacle_id in stamps or len(stamps) < 4 * self.tracker.cfg.max_tracks:  # per-id state bounded
                    stamps[d.obstacle_id] = max(stamps.get(d.obstacle_id, 0.0), d.stamp)
            else:
                self.stats.late += 1
        return ok

    # --- getters: the feed's lock stays in here ----------------------------------------------
    def predictions(self, t: float, stage_offsets_s: np.ndarray, near_enu_m: np.ndarray | None = None,
                    max_obstacles: int | None = None) -> list[ObstaclePrediction]:
        """Tracks expired at t; those that can come nearest to near_enu_m (sources.preselect:
        max_obstacles times `preselect_factor`; all without them) predicted over the horizon,
        outside the lock: the tick's cost does not grow with what publishers send."""
        horizon_s = float(np.max(stage_offsets_s)) if len(stage_offsets_s) else 0.0
        k = None if max_obstacles is None else max_obstacles * self.sources.cfg.preselect_factor
        with self.lock:  # only the ranking and the copies of what is kept
            self.sources.expire(t)
            ests = self.sources.estimates(self._clock(), near_enu_m, k, horizon_s)
        return src.predict(ests, t, stage_offsets_s, self.tracker)

    def track_count(self) -> int:
        with self.lock:
            return self.sources.count()

    def accept_age_s(self, now_mono: float) -> float | None:
        """Since the last accepted detection (None before the first)."""
        with self.lock:
            last = self.stats.last_accept_mono if self.stats.accepted else None
        return None if last is None else now_mono - last

    def snapshot(self, t: float) -> list[tuple[str, float, np.ndarray, np.ndarray]]:
        """(id, radius, mean at t, covariance at t) of every obstacle, from its chosen source."""
        with self.lock:
            ests = self.sources.estimates(self._clock())
        # predict_many alone: no ObstaclePrediction copies (this runs in the tick)
        m, c = predict_many([e for _, e in ests], t, np.zeros(1), self.tracker.cfg)
        return [(e.obstacle_id, e.radius_m, m[i, 0], c[i, 0]) for i, (_, e) in enumerate(ests)]

    def truth_snapshot(self) -> dict[str, tuple[tuple[float, float], float]]:
        with self.lock:
            return dict(self.truth)

    def stats_dict(self) -> dict[str, Any]:
        with self.lock:
            return {**self.stats.as_dict(), "tracks": self.sources.count(), "evicted": self.tracker.evicted,
                    "sources": self.sources.stats_dict()}

    def _reject(self, cause: str, detail: str) -> None:
        with self.lock:
            self.stats.rejected[cause] += 1
            first = cause not in self._logged
            self._logged.add(cause)
        if first:
            log.warning("obstacle feed: rejected (%s): %s (further ones counted, not logged)", cause, detail[:120])


class Outputs:
    """The daemon's publishers: <p>/vehicles/<vid>/{state,plan,tracks}."""

    def __init__(self, session: zenoh.Session, prefix: str, vehicle_id: str) -> None:
        enc = zenoh.Encoding.APPLICATION_JSON
        base = f"{prefix}/vehicles/{vehicle_id}"
        self.state = session.declare_publisher(f"{base}/state", encoding=enc)
        self.plan = session.declare_publisher(f"{base}/plan", encoding=enc)
        self.tracks = session.declare_publisher(f"{base}/tracks", encoding=enc)

    def close(self) -> None:
        for p in (self.state, self.plan, self.tracks):
            p.undeclare()
