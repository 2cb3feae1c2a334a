"""Does the tracker's spread cover where the obstacles go? Calibration by motion, no vehicle.

    python -m tools.tracker_calibration --first-world 3000 --worlds 40      # tuning worlds
    python -m tools.tracker_calibration --scenario scenarios/env1.toml --json

Each world's obstacles move as in the simulator (mock_vehicle.world), its detector measures
them, and the tracker the daemon runs (core.tracking) folds the detections in. Every
`--every` seconds the tracker predicts each obstacle at the stage offsets `--offsets`; when
that time comes, the true position is compared with the prediction: its NEES (e' P^-1 e, chi^2
with 2 degrees of freedom if the spread is honest: median 1.39, 1 % beyond 9.21). The chance
constraints (eq. 4-6) tighten each half-space by the spread along its normal; a spread that
is too small there is too small here, so this checks the spread's size, not a row's own tail
at its delta. Figures per motion and offset: the median NEES and the share beyond the 99 %
ellipse, pooled, the share's interval resampling worlds (samples within a world are
correlated in time). Every world uses the same `--seed`, as the experiments do.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.contracts.scenario import Scenario, load_scenario
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from tools import stats
from tools.worlds import generate

F64 = NDArray[np.float64]
CHI2_2_99 = 9.2103   # chi^2, 2 degrees of freedom, 99 %


def nees(err_xy: F64, cov_m2: F64) -> float:
    """e' P^-1 e: the squared error in units of the prediction's own spread."""
    return float(err_xy @ np.linalg.solve(cov_m2, err_xy))


@dataclass(frozen=True)
class Sample:
    world: str
    motion: str
    offset_s: float
    nees: float


def calibrate(sc: Scenario, world_name: str, seed: int, seconds: float, every_s: float,
              offsets_s: Sequence[float], hz: float = 100.0,
              tracker_cfg: TrackerConfig | None = None) -> list[Sample]:
    """The samples of one world: its obstacles, detector and the tracker, for `seconds`."""
    world = ObstacleWorld(sc.obstacles, seed, t0=0.0)
    detector = Detector(sc.detector, seed + 7919, t0=0.0)
    tracker = ObstacleTracker(tracker_cfg)
    motion = {o.id: o.motion for o in sc.obstacles}
    offsets = np.asarray(offsets_s, dtype=float)
    pending: list[tuple[float, float, str, F64, F64]] = []   # (due, offset, id, mean, cov)
    out: list[Sample] = []
    next_ask = 1.0   # a second of detections first
    steps = int(round(seconds * hz))
    t_end = steps / hz
    for k in range(steps + 1):
        t = k / hz
        world.advance(t)
        for det in detector.detections(t, world):
            tracker.update(det)
        if t >= next_ask - 1e-9:   # asked first, so that an offset of 0 meets the truth of now
            next_ask += every_s
            tracker.expire(t)
            for p in tracker.predict(t, offsets):
                for j, off in enumerate(offsets):
                    if t + off <= t_end + 0.5 / hz:
                        pending.append((t + off, float(off), p.obstacle_id, p.means_enu_m[j], p.covs_enu_m2[j]))
        truth = {oid: pos for oid, pos, _r, _v in world.truth()}
        keep = []
        for due, off, oid, mean, cov in pending:   # at the grid time nearest the stage's
            if due <= t + 0.5 / hz:
                out.append(Sample(world_name, motion[oid], off, nees(truth[oid] - mean, cov)))
            else:
                keep.append((due, off, oid, mean, cov))
        pending = keep
    return out


@dataclass(frozen=True)
class Row:
    motion: str
    offset_s: float
    samples: int
    worlds: int
    nees_median: float
    beyond_99: float                            # the pooled share
    beyond_99_ci95: tuple[float, float] | None  # bootstrap over worlds (None with one world)


def summarize(samples: Sequence[Sample]) -> list[Row]:
    """Per motion and offset: samples, worlds, the median NEES and the share beyond 99 %, both
    pooled; the share's interval resamples worlds (stats.clustered_ratio_ci), as samples within
    a world are correlated."""
    by: dict[tuple[str, float], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for s in samples:
        by[(s.motion, s.offset_s)][s.world].append(s.nees)
    rows = []
    for (motion, off), worlds in sorted(by.items()):
        every = np.concatenate([np.asarray(v) for v in worlds.values()])
        beyond = [int(np.sum(np.asarray(v) > CHI2_2_99)) for v in worlds.values()]
        n = [len(v) for v in worlds.values()]
        ci = stats.clustered_ratio_ci(beyond, n) if len(n) > 1 else None
        rows.append(Row(motion, off, int(len(every)), len(worlds), round(float(np.median(every)), 3),
                        round(sum(beyond) / sum(n), 4), None if ci is None else (round(ci[1], 4), round(ci[2], 4))))
    return rows


def markdown(rows: Sequence[Row]) -> str:
    head = ("| motion | offset s | worlds | samples | median NEES (1.39 if honest) | beyond the 99 % ellipse "
            "[95 %, over worlds] |\n|---|---|---|---|---|---|\n")
    return head + "\n".join(
        f"| {r.motion} | {r.offset_s:g} | {r.worlds} | {r.samples} | {r.nees_median:.2f} | "
        f"{100 * r.beyond_99:.1f} % {_interval(r.beyond_99_ci95)} |" for r in rows)


def _interval(ci: tuple[float, float] | None) -> str:
    return "(one world: no interval)" if ci is None else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.tracker_calibration", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", help="a scenario file (instead of generated worlds)")
    ap.add_argument("--first-world", type=int, default=3000, help="the first generated world (tools.worlds seed)")
    ap.add_argument("--worlds", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1, help="the obstacles' and the detector's seed")
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--every", type=float, default=0.5, help="predict this often, s")
    ap.add_argument("--offsets", default="0.1,1,3", help="offsets ahead to check, s (comma-separated; the "
                    "controller's stages are 0.1 .. 3 s)")
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    offsets = [float(x) for x in a.offsets.split(",")]
    if a.scenario:
        worlds = [(a.scenario, load_scenario(a.scenario))]
    else:
        worlds = [(f"tools.worlds seed {s}", generate(s)) for s in range(a.first_world, a.first_world + a.worlds)]
    samples = [s for name, sc in worlds for s in calibrate(sc, name, a.seed, a.seconds, a.every, offsets)]
    rows = summarize(samples)
    if a.json:
        for r in rows:
            print(json.dumps(asdict(r)))
    else:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
