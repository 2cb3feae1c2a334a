"""Benchmark of the tracker's update: CPU time per detection of each model.

    python -m tools.bench_tracker [--rounds 5] [--json]
    python -m tools.bench_tracker --against DIR [--rounds 5]   # against another checkout, in turn

Seven obstacles (four parked with a spread, three crossing at 1 m/s) detected at 20 Hz for
20 s, 2800 detections per model and round, each update timed alone in CPU time
(time.process_time_ns, after `compiled.warm_up()`); the figures are the median, p99 and mean
over all rounds, and what 7 obstacles at 20 Hz cost per simulated second (mean x 140).
`--against DIR` runs the same workload on the code in DIR (a checkout of another commit: `git
worktree add` or `git archive | tar -x`, its numba cache filled), the two in separate
processes and in turn, round by round, so that a loaded machine weighs on both alike; it adds
the ratio DIR / this tree. Only the public API is used (ObstacleTracker, TrackerConfig,
Detection, compiled.warm_up), so any version of the tracker can be measured.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

MODELS = ("static", "auto", "constant_velocity")
N_OBSTACLES, RATE_HZ, SECONDS = 7, 20.0, 20.0
ROOT = Path(__file__).resolve().parents[1]


def _detections(seed: int) -> list[Any]:
    from smpc_offboard.contracts.types import Detection

    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(SECONDS * RATE_HZ)):
        t = 1.7e9 + k / RATE_HZ
        for i in range(N_OBSTACLES):
            centre = np.array([10.0 * i, 0.0])
            moving = i % 2 == 1
            pos = centre + (np.array([0.0, 1.0]) * (k / RATE_HZ) if moving else rng.normal(size=2) * 0.5)
            out.append(Detection(f"o{i}", t, pos + rng.normal(size=2) * 0.1, 2.0, 0.04 * np.eye(2)))
    return out


def measure_round(seed: int) -> dict[str, list[int]]:
    """One round: every model on the same detections; the CPU time of each update, ns."""
    from smpc_offboard.core import compiled
    from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig

    compiled.warm_up()
    dets = _detections(seed)
    out: dict[str, list[int]] = {}
    for model in MODELS:
        tr = ObstacleTracker(TrackerConfig(model=model))  # type: ignore[arg-type]
        ns = []
        for d in dets:
            t0 = time.process_time_ns()
            tr.update(d)
            ns.append(time.process_time_ns() - t0)
        out[model] = ns
    return out


def _run_in(tree: Path, seed: int) -> dict[str, list[int]]:
    """measure_round in a fresh process on the code in `tree`."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    # run as code from `tree` (sys.path[0] is the tree with -c), whether or not it has this file
    code = (f"import runpy, sys; sys.argv = ['bench_tracker', '--worker', '--seed', '{seed}']; "
            f"runpy.run_path({str(Path(__file__).resolve())!r}, run_name='__main__')")
    res = subprocess.run([sys.executable, "-c", code], cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def summarize(ns: list[int]) -> dict[str, float]:
    us = np.asarray(ns, float) / 1e3
    return {"median_us": round(float(np.median(us)), 2), "p99_us": round(float(np.percentile(us, 99)), 2),
            "mean_us": round(float(np.mean(us)), 2),
            "ms_per_sim_s": round(float(np.mean(us)) * N_OBSTACLES * RATE_HZ / 1e3, 3)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--against", type=Path, help="a checkout of other code, run in turn with this tree")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        print(json.dumps(measure_round(a.seed)), flush=True)
        return 0
    trees = {"this": ROOT} if a.against is None else {"this": ROOT, "against": a.against.resolve()}
    times: dict[str, dict[str, list[int]]] = {k: {m: [] for m in MODELS} for k in trees}
    for r in range(a.rounds):
        for name, tree in trees.items():
            got = measure_round(r) if a.against is None else _run_in(tree, r)
            for m in MODELS:
                times[name][m].extend(got[m])
    report = {name: {m: summarize(times[name][m]) for m in MODELS} for name in trees}
    if a.against is not None:
        report["ratio_against_over_this"] = {
            m: {k: round(report["against"][m][k] / report["this"][m][k], 2) for k in ("median_us", "p99_us", "mean_us")}
            for m in MODELS}
    if a.json:
        print(json.dumps(report))
        return 0
    for name in trees:
        print(f"{name} ({trees[name]}):")
        for m in MODELS:
            s = report[name][m]
            print(f"  {m:18s} median {s['median_us']:8.2f} us  p99 {s['p99_us']:8.2f} us  mean {s['mean_us']:8.2f} us"
                  f"  -> {s['ms_per_sim_s']:7.3f} ms per simulated s ({N_OBSTACLES} obstacles at {RATE_HZ:g} Hz)")
    if a.against is not None:
        for m in MODELS:
            q = report["ratio_against_over_this"][m]
            print(f"  ratio against / this, {m:18s} median {q['median_us']:6.2f}  p99 {q['p99_us']:6.2f}  "
                  f"mean {q['mean_us']:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
