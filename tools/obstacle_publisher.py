"""The obstacle publisher: simulated moving cylinders over Zenoh, on the wall clock.

    python -m tools.obstacle_publisher --scenario scenarios/env1.toml [--rate HZ] [--seed N]
        [--noise M] [--dropout P] [--delay S] [--outage START:SECONDS] [--truth-log PATH]
        [--publish detections|tracks|both] [--tracker-model auto|static|constant_velocity]
        [--tracks-only ID,ID] [--zenoh-config FILE | --connect ENDPOINT] [--prefix P] [--duration S]

A thin CLI over mock_vehicle.world: publishes <p>/obstacles/<id>/detection (noise, dropout,
delay, outages) and <p>/obstacles/<id>/truth (at every redraw and >= 10 Hz, untouched by the
detector's faults, also written to the CSV truth log). With `--publish tracks` it is the
obstacle-tracker publisher: the project's tracker (smpc_offboard.core.tracking.tracker, `--tracker-model`)
filters the detections and each update goes out as a track, <p>/obstacles/<id>/track
(`smpc.obstacle.track/1`: mean, covariance, model, mode probabilities); `both` sends both
(the daemon uses the track and counts the detections); `--tracks-only` limits the tracks to
some ids and sends detections for the others (a mixed feed). A zenoh client of
tcp/127.0.0.1:7447 by default. Prints a READY line and a rate summary; exits cleanly on
SIGINT and SIGTERM.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.contracts import wire
from smpc_offboard.contracts.events import kind, ready_line
from smpc_offboard.contracts.scenario import DetectorSpec, Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError
from smpc_offboard.contracts.types import Detection
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.zenoh_feed import DEFAULT_ENDPOINT, make_config
from tools.procs import start_seconds, stop_on_signals

TRUTH_HEADER = ["t_unix_s", "id", "x_enu_m", "y_enu_m", "radius_m"]


PUBLISHER_STATUS = kind("publisher.status", "t={elapsed_s:.0f}s detections={detections} ({rate_hz:.1f}/s) "
                        "tracks={tracks} truth={truth} dropped={dropped} silenced={silenced}")
PUBLISHER_EXIT = kind("publisher.exit", "exit t={elapsed_s:.1f}s detections={detections} tracks={tracks} "
                      "truth={truth} dropped={dropped} silenced={silenced}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="obstacle-publisher", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--rate", type=float, help="detector rate, Hz (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, help="detection noise std, m (default: the scenario's)")
    ap.add_argument("--dropout", type=float, help="probability a detection is lost")
    ap.add_argument("--delay", type=float, help="detection latency, s")
    ap.add_argument("--outage", type=start_seconds, action="append", default=[],
                    help="START:SECONDS after start, the sensor is silent (the world goes on)")
    ap.add_argument("--truth-log", type=Path)
    ap.add_argument("--truth-rate", type=float, default=20.0, help="truth at >= this rate and every redraw")
    ap.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config (replaces the default)")
    ap.add_argument("--connect", default=DEFAULT_ENDPOINT, help="endpoint of the daemon (default config)")
    ap.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the daemon")
    ap.add_argument("--prefix", default="smpc")
    ap.add_argument("--frame", choices=["world_enu", "wgs84"], default="world_enu",
                    help="detection positions in world ENU, or as lat/lon (needs the scenario's world_origin_lla)")
    ap.add_argument("--publish", choices=["detections", "tracks", "both"], default="detections",
                    help="raw detections (default), the tracker's tracks, or both")
    ap.add_argument("--tracker-model", choices=["auto", "static", "constant_velocity"], default="auto",
                    help="--publish tracks: the tracker's motion model (default auto: IMM of the two)")
    ap.add_argument("--tracks-only", default="",
                    help="--publish tracks: comma-separated ids sent as tracks, the others as detections")
    ap.add_argument("--duration", type=float, default=0.0, help="exit after S seconds (0: run)")
    ap.add_argument("--summary-every", type=float, default=10.0, help="rate summary period, s (0: off)")
    return ap


class Publishing:
    """The world, the detector and the tracker on the wall clock, put on the session's keys."""

    def __init__(self, a: argparse.Namespace, sc: Scenario, det_spec: DetectorSpec, session: Any,
                 as_track: set[str], as_detection: set[str]) -> None:
        self.a, self.sc, self.as_track, self.as_detection = a, sc, as_track, as_detection
        enc = zenoh.Encoding.APPLICATION_JSON
        self.pubs = {o.id: tuple(session.declare_publisher(f"{a.prefix}/obstacles/{o.id}/{what}", encoding=enc)
                                 for what in ("detection", "truth", "track")) for o in sc.obstacles}
        self.tracker = ObstacleTracker(TrackerConfig(model=a.tracker_model))
        self.wall0, self.mono0 = time.time(), time.monotonic()
        self.world = ObstacleWorld(sc.obstacles, a.seed, t0=0.0)
        self.detector = Detector(det_spec, a.seed + 7919, t0=0.0, outages=a.outage)
        self.truth_fh = a.truth_log.open("w", newline="") if a.truth_log else None
        self.truth_w = csv.writer(self.truth_fh) if self.truth_fh else None
        if self.truth_w:
            self.truth_w.writerow(TRUTH_HEADER)
        self.n_det = self.n_truth = self.n_tracks = 0
        self.last_truth = -1.0

    def step(self, t: float) -> None:
        a, world, detector = self.a, self.world, self.detector
        world.advance(t)
        if detector.due(t):
            detector.measure(t, world)
        for d in detector.release(t):
            msg = Detection(d.obstacle_id, self.wall0 + d.stamp, d.position_enu_m, d.radius_m, d.covariance_m2)
            if d.obstacle_id in self.as_detection:
                self.pubs[d.obstacle_id][0].put(wire.encode_detection(msg, a.frame, self.sc.scenario.world_origin_lla))
                self.n_det += 1
            if d.obstacle_id in self.as_track and self.tracker.update(msg):
                est = self.tracker.estimate(self.tracker.tracks[d.obstacle_id])
                self.pubs[d.obstacle_id][2].put(wire.encode_track(est))
                self.n_tracks += 1
        if any(ob.redrawn for ob in world.obs) or t - self.last_truth >= 1.0 / a.truth_rate:
            stamp = self.wall0 + t
            for oid, pos, r, vel in world.truth():
                tr = wire.Truth(oid, stamp, (float(pos[0]), float(pos[1])), r, (float(vel[0]), float(vel[1])))
                self.pubs[oid][1].put(wire.encode_truth(tr))
                if self.truth_w:
                    self.truth_w.writerow([f"{stamp:.4f}", oid, f"{pos[0]:.4f}", f"{pos[1]:.4f}", f"{r:g}"])
                self.n_truth += 1
            for ob in world.obs:
                ob.redrawn = False
            self.last_truth = t

    def counts(self, t: float) -> dict[str, Any]:
        return {"elapsed_s": t, "detections": self.n_det, "truth": self.n_truth, "tracks": self.n_tracks,
                "dropped": self.detector.dropped, "silenced": self.detector.silenced}

    def close(self) -> None:
        if self.truth_fh:
            self.truth_fh.close()


def _detector_spec(a: argparse.Namespace, sc: Scenario) -> DetectorSpec:
    det_spec = sc.detector
    for k, v in (("rate_hz", a.rate), ("noise_m", a.noise), ("dropout", a.dropout), ("delay_s", a.delay)):
        if v is not None:
            det_spec = replace(det_spec, **{k: v})
    return det_spec


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        sc = load_scenario(a.scenario)
    except ConfigError as e:
        print(f"obstacle-publisher: {e}", file=sys.stderr)
        return 2
    if a.frame == "wgs84" and sc.scenario.world_origin_lla is None:
        print("obstacle-publisher: --frame wgs84 needs the scenario's world_origin_lla", file=sys.stderr)
        return 2
    only = {x for x in a.tracks_only.split(",") if x}
    unknown = only - {o.id for o in sc.obstacles}
    if unknown:
        print(f"obstacle-publisher: --tracks-only: no obstacle {', '.join(sorted(unknown))} in {a.scenario}",
              file=sys.stderr)
        return 2
    det_spec = _detector_spec(a, sc)
    stop = stop_on_signals()
    cfg = make_config("client", connect=[a.connect], file=a.zenoh_config, connect_timeout_s=a.connect_timeout)
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as e:
        print(f"obstacle-publisher: cannot open zenoh session: {e}", file=sys.stderr)
        return 1
    as_track = {o.id for o in sc.obstacles if a.publish != "detections" and (not only or o.id in only)}
    as_detection = {o.id for o in sc.obstacles if a.publish == "both" or o.id not in as_track}
    pub = Publishing(a, sc, det_spec, session, as_track, as_detection)
    print(ready_line("obstacle-publisher", obstacles=len(sc.obstacles), rate_hz=f"{det_spec.rate_hz:g}",
                     publish=a.publish, tracks=",".join(sorted(as_track)) or "-",
                     prefix=a.prefix, connect=a.connect if a.zenoh_config is None else a.zenoh_config,
                     scenario=sc.name), flush=True)
    next_summary = a.summary_every
    tick = 1.0 / max(det_spec.rate_hz, a.truth_rate, 100.0)
    try:
        while not stop.is_set():
            t = time.monotonic() - pub.mono0
            if a.duration and t >= a.duration:
                break
            pub.step(t)
            if a.summary_every and t >= next_summary:
                print(PUBLISHER_STATUS(pub.wall0 + t, rate_hz=pub.n_det / t, **pub.counts(t)).line(), flush=True)
                next_summary += a.summary_every
            time.sleep(max(0.0, tick - ((time.monotonic() - pub.mono0) - t)))
    finally:
        pub.close()
        t = time.monotonic() - pub.mono0
        print(PUBLISHER_EXIT(pub.wall0 + t, **pub.counts(t)).line(), flush=True)
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
