"""The in-process simulator's speed (simulated s per wall s) and where its time goes.

    python -m tools.bench_sim [SCENARIO] [--seeds 3] [--repeats 2] [--set KEY=VALUE ...] [--json]

Flies seeds 1..N of the scenario with the default controller (`tools.sim.fly`, the
experiments' flight), each `--repeats` times, and prints the speed per seed (the best of its
repeats: the machine's drift only ever slows a run) with the median over seeds. One more
flight of seed 1, its parts timed (controller step, the mock's autopilot and plant, the
tracker's updates and predictions, the world and detector, the daemon-side conversions), gives
the share of each and the peer figure: the speed the controller's step alone allows (simulated
seconds over the seconds spent in it), the cap of any plant, however cheap. The timers cost
about 1 us a call, so that flight runs a few per cent slower than the untimed ones.

The other side of that cap, the speed with the controller free: seed 1 flown again with each
step's result replayed from the first flight (the flight is deterministic, so the replay flies
the same bits, and it is checked to), then with the tracker's predictions replayed and its
updates skipped too. What is left is the cost of everything a faster controller, or a faster
tracker, cannot take off; DAQP's own solve time (its figure, per simulated second) is what a
compiled step would still pay.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from mock_vehicle.autopilot import Autopilot
from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.contracts.tomlconf import with_overrides
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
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
    (sim, "estimated_state", "telemetry to the daemon's VehicleState"),
    (sim, "send_setpoint", "setpoint to the autopilot (SET_ATTITUDE_TARGET's frames)"),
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


@contextmanager
def replayed() -> Iterator[dict[str, Any]]:
    """Record, then replay: a flight inside with tape["mode"] = "record" records each controller
    step's result and each tick's predictions; with "controller" a flight gets the steps from the
    tape instead of computing them, with "both" the predictions too (the tracker's updates
    skipped). Setting the mode starts the tape again from its beginning (replay_speeds does)."""
    tape: dict[str, Any] = {"step": [], "pred": [], "mode": "record", "cursor": {"step": 0, "pred": 0}}
    step, predictions, update = SmpcController.step, sim._predictions, ObstacleTracker.update

    def take(kind: str) -> Any:
        i = tape["cursor"][kind]
        tape["cursor"][kind] = i + 1
        return tape[kind][i]

    def step_r(self: SmpcController, *a: Any, **k: Any) -> Any:
        if tape["mode"] != "record":
            return take("step")
        out = step(self, *a, **k)
        tape["step"].append(out)
        return out

    def predictions_r(*a: Any, **k: Any) -> Any:
        if tape["mode"] == "both":
            return take("pred")
        out = predictions(*a, **k)
        if tape["mode"] == "record":
            tape["pred"].append(out)
        return out

    def update_r(self: ObstacleTracker, d: Any) -> bool:
        return True if tape["mode"] == "both" else update(self, d)

    SmpcController.step, sim._predictions, ObstacleTracker.update = step_r, predictions_r, update_r  # type: ignore[method-assign,assignment]
    try:
        yield tape
    finally:
        SmpcController.step, sim._predictions, ObstacleTracker.update = step, predictions, update  # type: ignore[method-assign,assignment]


def replay_speeds(sc: Any, seed: int, ctl: Any = None, trk: Any = None) -> dict[str, Any]:
    """seed's flight recorded once, then flown with the controller's steps replayed, then with
    the tracker's work replayed too: their speeds, DAQP's own solve time per simulated second
    (the recorded steps' figure) and the flights; raises if a replay leaves the recording."""
    out: dict[str, Any] = {}
    with replayed() as tape:
        ref = sim.fly(sc, ctl, sim.SimOptions(seed=seed), trk)
        sim_s = float(ref.t[-1] - ref.t[0]) if len(ref.t) > 1 else 0.0
        solver_s = sum(r.diagnostics.solve_time_s for r in tape["step"])
        out["solver_own_ms_per_sim_s"] = round(1000.0 * solver_s / sim_s, 1) if sim_s > 0 else None
        gc.collect()
        gc.freeze()  # the tape's objects out of the collector's walks: they would slow the replays
        try:
            for mode, key in (("controller", "controller_free_x"), ("both", "controller_and_tracker_free_x")):
                tape["mode"], tape["cursor"] = mode, {"step": 0, "pred": 0}
                fl = sim.fly(sc, ctl, sim.SimOptions(seed=seed), trk)
                if not (np.array_equal(fl.t, ref.t) and np.array_equal(fl.pos_enu_m, ref.pos_enu_m)):
                    raise RuntimeError("the replayed flight left the recorded one: the simulator is not deterministic")
                out[key], out[f"{mode}_flight"] = round(fl.sim_speed_x, 2), fl
        finally:
            gc.unfreeze()
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.bench_sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="scenarios/env1.toml")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2, help="flights per seed; the best counts")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of words")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a controller key (guide.enabled=false), or tracker.model=static: what is flown")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    trk_set = [kv.split("=", 1)[1].strip() for kv in a.set if kv.strip().startswith("tracker.model=")]
    ctl = sim.controller_from_overrides([kv for kv in a.set if not kv.strip().startswith("tracker.")])
    trk = with_overrides(TrackerConfig(), {"model": trk_set[-1]}, "--set tracker") if trk_set else None
    speeds, cpu_speeds = [], []
    for seed in range(1, a.seeds + 1):
        runs = [sim.fly(sc, ctl, sim.SimOptions(seed=seed), trk) for _ in range(max(1, a.repeats))]
        best = max(runs, key=lambda f: f.sim_speed_x)
        speeds.append(best.sim_speed_x)
        # the same flight's simulated seconds per CPU second, over the same loop as its wall time
        cpu_speeds.append(best.sim_speed_x * best.wall_s / max(best.cpu_s, 1e-9))
        if not a.json:
            each = ", ".join(f"{f.sim_speed_x:.2f}" for f in runs)
            print(f"seed {seed}: {best.sim_speed_x:.2f}x real time ({best.sim_speed_x * best.wall_s:.1f} s simulated "
                  f"in {best.wall_s:.2f} s; runs {each})", flush=True)
    acc: defaultdict[str, float] = defaultdict(float)
    with timed(PARTS, acc):
        fl = sim.fly(sc, ctl, sim.SimOptions(seed=1), trk)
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
           # simulated s per CPU s of this process: a virtual machine's stolen time (40 % at times
           # on this one) slows the wall figures, not this one, which compares code across sittings
           "sim_cpu_speed_x_median": round(statistics.median(cpu_speeds), 2),
           "sim_cpu_speed_x": [round(s, 2) for s in cpu_speeds],
           "timed_flight_speed_x": round(fl.sim_speed_x, 2), "share_pct": shares,
           "controller_cap_x": round(sim_s / step_s, 1) if step_s > 0 else None,
           "controller_step_ms_p50": round(float(statistics.median(fl.step_ms)), 3),
           "ms_per_sim_s": ms_per_sim_s, "goal_ms_per_sim_s": round(1000.0 / GOAL_X, 1)}
    caps = replay_speeds(sc, 1, ctl, trk)
    out.update({k: caps[k] for k in ("solver_own_ms_per_sim_s", "controller_free_x", "controller_and_tracker_free_x")})
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"median over {a.seeds} seeds: {out['sim_speed_x_median']}x real time "
          f"({out['sim_cpu_speed_x_median']}x per CPU second of this process)")
    print(f"seed 1 with its parts timed: {out['timed_flight_speed_x']}x; share of the wall time, and wall ms per "
          f"simulated second (the {GOAL_X:g}x goal allows {out['goal_ms_per_sim_s']} ms in all):")
    for part, pct in shares.items():
        print(f"  {pct:5.1f} %  {ms_per_sim_s[part]:6.1f} ms  {part}")
    print(f"the controller's step alone allows {out['controller_cap_x']}x "
          f"(step median {out['controller_step_ms_p50']} ms at 50 Hz)")
    print(f"with the controller free (its steps replayed): {out['controller_free_x']}x; with the tracker free too: "
          f"{out['controller_and_tracker_free_x']}x (the cap of any controller and tracker, however fast)")
    print(f"DAQP's own solve time: {out['solver_own_ms_per_sim_s']} ms per simulated second (what a compiled step "
          f"would still pay)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
