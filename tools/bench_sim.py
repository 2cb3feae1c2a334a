"""The in-process simulator's speed (simulated s per wall s) and where its time goes.

    python -m tools.bench_sim [SCENARIO] [--seeds 3] [--repeats 2] [--json]

Flies seeds 1..N of the scenario with the default controller (`tools.sim.fly`, the
experiments' flight), each `--repeats` times, and prints the speed per seed (the best of its
repeats: the machine's drift only ever slows a run) with the median over seeds. One more
flight of seed 1, its parts timed (controller step, the mock's autopilot and plant, the
tracker's updates and predictions, the world and detector, the daemon-side conversions), gives
the share of each and the peer figure: the speed the controller's step alone allows (simulated
seconds over the seconds spent in it), the cap of any plant, however cheap. The timers cost
about 1 us a call, so that flight runs a few per cent slower than the untimed ones.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from mock_vehicle.autopilot import Autopilot
from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.controller import SmpcController
from smpc_offboard.scenario import load_scenario
from smpc_offboard.tracker import ObstacleTracker
from tools import sim

GOAL_X = 20.0  # issue 12: simulated seconds per wall second, one core, env1, default controller

# what is timed: (owner, attribute, part)
PARTS: tuple[tuple[Any, str, str], ...] = (
    (SmpcController, "step", "controller step"),
    (Autopilot, "step", "autopilot and plant (250 Hz)"),
    (ObstacleTracker, "update", "tracker update"),
    (ObstacleTracker, "predict", "tracker predictions"),
    (ObstacleWorld, "advance", "world and detector"),
    (ObstacleWorld, "truth", "world and detector"),
    (Detector, "measure", "world and detector"),
    (Detector, "release", "world and detector"),
    (sim, "_state", "telemetry to the daemon's VehicleState"),
    (sim, "_send", "setpoint to the autopilot (SET_ATTITUDE_TARGET's frames)"),
)


@contextmanager
def timed(parts: tuple[tuple[Any, str, str], ...], acc: defaultdict[str, float]) -> Iterator[None]:
    """Each part's callable wrapped to add its wall time to acc[part]; restored on exit."""
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in parts]

    def wrap(f: Callable[..., Any], part: str) -> Callable[..., Any]:
        def g(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                acc[part] += time.perf_counter() - t0
        return g

    try:
        for (owner, name, part), (_, _, f) in zip(parts, saved, strict=True):
            setattr(owner, name, wrap(f, part))
        yield
    finally:
        for owner, name, f in saved:
            setattr(owner, name, f)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="scenarios/env1.toml")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2, help="flights per seed; the best counts")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of words")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    speeds = []
    for seed in range(1, a.seeds + 1):
        runs = [sim.fly(sc, None, sim.SimOptions(seed=seed)) for _ in range(max(1, a.repeats))]
        best = max(runs, key=lambda f: f.sim_speed_x)
        speeds.append(best.sim_speed_x)
        if not a.json:
            each = ", ".join(f"{f.sim_speed_x:.2f}" for f in runs)
            print(f"seed {seed}: {best.sim_speed_x:.2f}x real time ({best.sim_speed_x * best.wall_s:.1f} s simulated "
                  f"in {best.wall_s:.2f} s; runs {each})", flush=True)
    acc: defaultdict[str, float] = defaultdict(float)
    with timed(PARTS, acc):
        fl = sim.fly(sc, None, sim.SimOptions(seed=1))
    sim_s = fl.sim_speed_x * fl.wall_s
    shares = {part: round(100.0 * s / fl.wall_s, 1) for part, s in sorted(acc.items(), key=lambda kv: -kv[1])}
    shares["the rest (the loop, recording, scoring)"] = round(100.0 - sum(shares.values()), 1)
    step_s = acc["controller step"]
    # wall ms per simulated second, per part; the 20x goal allows 1000 / 20 = 50 ms in all
    ms_per_sim_s = {part: round(1000.0 * s / sim_s, 1) for part, s in sorted(acc.items(), key=lambda kv: -kv[1])}
    ms_per_sim_s["the rest (the loop, recording, scoring)"] = round(
        1000.0 * fl.wall_s / sim_s - sum(ms_per_sim_s.values()), 1)
    out = {"scenario": sc.name, "seeds": a.seeds, "repeats": a.repeats,
           "sim_speed_x_median": round(statistics.median(speeds), 2),
           "sim_speed_x": [round(s, 2) for s in speeds],
           "timed_flight_speed_x": round(fl.sim_speed_x, 2), "share_pct": shares,
           "controller_cap_x": round(sim_s / step_s, 1) if step_s > 0 else None,
           "controller_step_ms_p50": round(float(statistics.median(fl.step_ms)), 3),
           "ms_per_sim_s": ms_per_sim_s, "goal_ms_per_sim_s": round(1000.0 / GOAL_X, 1)}
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"median over {a.seeds} seeds: {out['sim_speed_x_median']}x real time")
    print(f"seed 1 with its parts timed: {out['timed_flight_speed_x']}x; share of the wall time, and wall ms per "
          f"simulated second (the {GOAL_X:g}x goal allows {out['goal_ms_per_sim_s']} ms in all):")
    for part, pct in shares.items():
        print(f"  {pct:5.1f} %  {ms_per_sim_s[part]:6.1f} ms  {part}")
    print(f"the controller's step alone allows {out['controller_cap_x']}x "
          f"(step median {out['controller_step_ms_p50']} ms at 50 Hz)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
