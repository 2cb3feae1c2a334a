"""Bit-for-bit checks of the recorded results: full-trajectory digests of chosen settings.

    python -m tools.digests check [--only I ...] [--workers K] [--json]
    python -m tools.digests save              # after a change that is meant to move the bits

A change meant to be bit for bit (a faster kernel, a rearranged sum) must leave every flight
of the retired results (docs/results/history/*.jsonl) as it was. Flying them all again takes
hours; these 12 settings take about a minute and cover every experiment's code paths (the per-flight, per-obstacle and
per-stage risk, crossing obstacles with the IMM tracker, the true covariance and detections
as the predictions, the full model, the deterministic baseline, the current-point
linearization). Each flight's digest covers its times, true positions and velocities, the
setpoints, the references, the fallbacks and its counters. The stored digests
(docs/results/digests.json) were made with the numpy and BLAS the file names, OpenBLAS's
Haswell kernels and numpy's AVX2 code, which the tools hold to on any AVX2 machine
(smpc_offboard.app.numeric_env); on another build they may differ without any change of the
code. `check` exits 1 if any digest differs.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tools.procs import REPO_ROOT

if TYPE_CHECKING:
    from tools.sim import FlightRecord

STORE = REPO_ROOT / "docs" / "results" / "digests.json"

# (experiment, setting label, seed): one flight each, as the retired results of
# docs/results/history/ were flown (their label keys, the defaults of their day)
CASES: tuple[tuple[str, str, int], ...] = (
    ("risk-headline", '{"cross_track": 1.0, "gap": 2.0, "risk": "flight", "value": 0.01}', 1),
    ("risk-headline", '{"cross_track": 1.0, "env": "env2", "gap": 2.0, "risk": "flight", "value": 0.01}', 3),
    ("risk-headline", '{"risk": "stage", "value": 0.05}', 2),
    ("risk-headline", '{"recovery": 2.0, "risk": "obstacle", "value": 0.01}', 4),
    ("crossing", '{"cross_track": 1.0, "env": "env1", "gap": 2.0, "risk": "flight", "tracker": "auto"}', 5),
    ("crossing", '{"env": "env1"}', 6),
    ("covariance-sweep", '{"covariance": 2.0}', 7),
    ("chance-validity", '{"delta": 0.15, "predictions": "truth"}', 8),
    ("tracker-covariance", '{"predictions": "detections"}', 9),
    ("model", '{"model": "full"}', 10),
    ("environments", '{"controller": "deterministic-scp", "env": "env1"}', 11),
    ("linearization", '{"delta": 0.15, "linearization": "current"}', 12),
)

# What each case is against today's defaults: the retired rows' baseline (the per-stage risk,
# no gap floor, the hard speed per axis, no cross-track clamp) and the row's own values
_BASE = {"controller.risk.mode": "stage", "controller.risk.gap_width_m": 0.0,
         "controller.hard_limits.horizontal_speed": "axis", "controller.reference.cross_track_max_m": 0.0}
_CLAMP = {"controller.reference.cross_track_max_m": 1.0, "controller.hard_limits.horizontal_speed": "norm"}
_BUDGET = {"controller.risk.mode": "flight", "controller.risk.per_flight": 0.01, "controller.risk.delta": 0.5,
           "controller.risk.gap_width_m": 2.0}


def _fixed(c: float) -> dict[str, Any]:
    return {"controller.obstacles.covariance_source": "fixed",
            "controller.obstacles.fixed_covariance_m2": ((c, 0.0), (0.0, c))}


_ENV1, _ENV2 = "scenarios/env1.toml", "scenarios/env2.toml"
CONFIGS: tuple[tuple[str, str, dict[str, Any]], ...] = (   # (scenario, edit, overrides), in CASES' order
    (_ENV1, "", {**_CLAMP, **_BUDGET}),
    (_ENV2, "", {**_CLAMP, **_BUDGET}),
    (_ENV1, "", {**_BASE, "controller.risk.delta": 0.05}),
    (_ENV1, "", {**_BASE, "controller.risk.mode": "obstacle", "controller.risk.per_obstacle": 0.01,
                 "controller.risk.delta": 0.5, "controller.obstacles.recovery_acc_m_s2": 2.0}),
    (_ENV1, "crossing", {**_CLAMP, "controller.risk.mode": "flight", "controller.risk.gap_width_m": 2.0,
                         "tracker.model": "auto"}),
    (_ENV1, "crossing", {**_BASE, "tracker.model": "constant_velocity"}),
    (_ENV1, "", {**_BASE, "controller.risk.delta": 0.15, **_fixed(2.0)}),
    (_ENV1, "", {**_BASE, "controller.risk.delta": 0.15, "sim.predictions": "truth"}),
    (_ENV1, "", {**_BASE, "controller.risk.delta": 0.05, "sim.predictions": "detections"}),
    (_ENV1, "", {**_BASE, "controller.model": "full"}),
    (_ENV1, "", {**_BASE, **_fixed(0.0), "controller.obstacles.linearization": "converged"}),
    (_ENV1, "", {**_BASE, "controller.risk.delta": 0.15, "controller.obstacles.linearization": "current"}),
)


def digest(fl: FlightRecord) -> str:
    """The first 16 hex digits of a SHA-256 over the flight's arrays and counters."""
    h = hashlib.sha256()
    for a in (fl.t, fl.pos_enu_m, fl.vel_enu_m_s, fl.sp_q_enu_flu, fl.sp_thrust, fl.ref_enu_m):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr(fl.fallback).encode())
    h.update(repr((fl.boundary_ticks, fl.rows_tight, fl.rows_violated, fl.hard_limited, fl.risk_spent,
                   fl.goal_time_s)).encode())
    return h.hexdigest()[:16]


def fly_case(case: tuple[str, str, int]) -> dict[str, Any]:
    """One case's flight and digest."""
    from smpc_offboard.contracts.scenario import load_scenario
    from tools.experiment_table import Variant
    from tools.experiments import fly_setting, resolve
    from tools.sim import SimOptions
    from tools.worlds import EDITS

    name, key, seed = case
    path, edit, overrides = CONFIGS[CASES.index(case)]
    sc = load_scenario(REPO_ROOT / path)
    setting = resolve((), path, EDITS[edit](sc) if edit else sc, Variant(key, tuple(overrides.items())), SimOptions())
    fl = fly_setting(setting, seed)
    return {"experiment": name, "key": key, "seed": seed, "digest": digest(fl), "sim_speed_x": round(fl.sim_speed_x, 2)}


def build() -> dict[str, str]:
    """What the digests depend on besides the code: numpy and its BLAS, the kernels OpenBLAS
    runs (numpy's and scipy's, which numba's products use) and numpy's SIMD code on this CPU
    (smpc_offboard.app.numeric_env holds both to what the stored digests were made with)."""
    import scipy.linalg  # noqa: F401  (scipy's OpenBLAS loaded, to be named)
    from threadpoolctl import threadpool_info

    cfg = np.show_config(mode="dicts")
    cores = sorted({str(i.get("architecture")) for i in threadpool_info() if i.get("internal_api") == "openblas"})
    try:
        um = importlib.import_module("numpy._core._multiarray_umath")
        simd = [f for f in um.__cpu_dispatch__ if um.__cpu_features__.get(f)]
    except (ImportError, AttributeError):  # numpy's private names moved: say so, do not fail
        simd = ["unknown"]
    return {"numpy": np.__version__, "blas": str(cfg["Build Dependencies"]["blas"].get("version")),
            "blas_cores": " ".join(cores), "numpy_simd": " ".join(simd) or "baseline"}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.digests", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("check", "save"))
    ap.add_argument("--only", type=int, nargs="+", metavar="I", help="the cases of these indices (0-11)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--store", type=Path, default=STORE)
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    picked = [c for i, c in enumerate(CASES) if not args.only or i in args.only]
    if args.only and len(picked) != len(set(args.only)):
        print(f"tools.digests: --only takes indices 0..{len(CASES) - 1}", file=sys.stderr)
        return 2
    stored: dict[str, str] = {}
    if args.action == "check":
        try:
            data = json.loads(args.store.read_text())
        except (OSError, ValueError) as e:
            print(f"tools.digests: {args.store}: {e}", file=sys.stderr)
            return 2
        stored = {f"{c['experiment']} {c['key']} {c['seed']}": c["digest"] for c in data["cases"]}
    with ProcessPoolExecutor(max(1, min(args.workers, len(picked)))) as pool:
        results = list(pool.map(fly_case, picked))
    bad = 0
    for r in results:
        tag = f"{r['experiment']} {r['key']} {r['seed']}"
        r["same"] = stored.get(tag) == r["digest"] if args.action == "check" else None
        bad += r["same"] is False
        if not args.json:
            mark = {True: "same", False: "DIFFERS", None: "saved"}[r["same"]]
            print(f"{mark:8s} {r['digest']}  {tag}  ({r['sim_speed_x']}x)")
    if args.action == "save":
        args.store.write_text(json.dumps({"build": build(), "cases": [
            {k: r[k] for k in ("experiment", "key", "seed", "digest")} for r in results]}, indent=1) + "\n")
    if args.json:
        print(json.dumps({"action": args.action, "differ": bad, "cases": results}))
    elif args.action == "check":
        print(f"{len(results) - bad} of {len(results)} flights bit for bit as stored" +
              ("" if not bad else f"; {bad} differ (stored with {data.get('build')}, this is {build()})"))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
