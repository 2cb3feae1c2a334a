"""Monte Carlo experiments: the paper's section VI and beyond, on the in-process simulator.

    python -m tools.experiments NAME [--seeds N] [--json] [--workers K] [--scheduler ADDRESS]
    python -m tools.experiments list
    python -m tools.experiments NAME --markdown        # the table of docs/results.md, from the JSONL

Each seed of each setting is one flight of `tools.sim.fly` (the mock's full plant and
autopilot, the obstacle world and detector, the project's tracker and controller):
deterministic for a seed. Seeds run in parallel: `--workers K` local processes (default: all
cores), or `--scheduler ADDRESS` on an existing Dask distributed cluster. Every finished seed
is appended to `runs/experiments/NAME.jsonl` (`--out DIR`) at once; a rerun skips the seeds
already there, so a sweep survives an interruption (and can be grown with more seeds).

With --json: one JSON object per setting, its swept values first, then `seeds`,
`collisions_mean` (collision steps per flight, the paper's count), `collisions_ci95`
(exact Poisson when most flights have none, else a bootstrap over seeds),
`collision_free_rate` and `goal_rate` (with Clopper-Pearson intervals), `min_clearance_m`,
`time_to_goal_s`, `max_speed_m_s`, `sim_speed_x`, and for the validity experiments the
frequency with which the true obstacle violated an active (tight) half-space, pooled over
stages with a bootstrap clustered by seed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from smpc_offboard.contracts.scenario import ObstacleSpec, Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import load_section
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.tracking.tracker import TrackerConfig
from tools import stats
from tools.procs import REPO_ROOT

if TYPE_CHECKING:
    from tools.sim import Flight

RESULTS = REPO_ROOT / "runs" / "experiments"
TIMING_KEYS = ("sim_speed_x", "step_ms_p50", "step_ms_p99", "wall_s")  # vary run to run: not results


@dataclass(frozen=True)
class Setting:
    """One row of an experiment: what is swept (label) and how a flight is configured."""

    label: tuple[tuple[str, Any], ...]         # the swept values, e.g. (("delta", 0.15),)
    scenario: str
    controller: tuple[tuple[str, Any], ...] = ()   # ControllerConfig keys (dotted)
    tracker: tuple[tuple[str, Any], ...] = ()
    sim: tuple[tuple[str, Any], ...] = ()          # SimOptions fields
    edit: str = ""                                 # a named scenario change (EDITS)

    @property
    def key(self) -> str:
        return json.dumps(dict(self.label), sort_keys=True)


@dataclass(frozen=True)
class Experiment:
    name: str
    about: str
    settings: tuple[Setting, ...]
    seeds: int = 100                               # the default number of seeds
    paper: dict[str, str] = field(default_factory=dict)   # setting key -> the paper's figure


def _s(label: dict[str, Any], scenario: str = "scenarios/env1.toml", *, controller: dict[str, Any] | None = None,
       tracker: dict[str, Any] | None = None, sim: dict[str, Any] | None = None, edit: str = "") -> Setting:
    return Setting(tuple(label.items()), scenario, tuple((controller or {}).items()), tuple((tracker or {}).items()),
                   tuple((sim or {}).items()), edit)


# the two defaults that came with the reference's cross-track clamp, for the rows that fly them
DEFAULT_SINCE_CLAMP: dict[str, Any] = {"reference_cross_track_max_m": 1.0, "hard_limits.horizontal_speed": "norm"}


def _fixed(c: float) -> dict[str, Any]:
    return {"covariance_source": "fixed", "fixed_covariance_m2": [[c, 0.0], [0.0, c]]}


def experiments(fixed: bool = False) -> dict[str, Experiment]:
    env = {"env1": "scenarios/env1.toml", "env2": "scenarios/env2.toml"}
    deltas = (0.35, 0.25, 0.15, 0.05, 0.01)
    tol_ctl = (lambda d: {"delta": d, **_fixed(1.0)}) if fixed else (lambda d: {"delta": d})
    out = [
        Experiment("smoke", "CI's smoke sweep: the short scenario at two deltas",
                   tuple(_s({"delta": d}, "scenarios/short.toml", controller={"delta": d}) for d in (0.05, 0.15)),
                   seeds=2),
        Experiment("environments", "Fig. 5-8: the SMPC (delta 0.05, the tracker's covariance) against the "
                   "deterministic controller (the obstacles' means, no covariance), environments 1 and 2",
                   tuple(_s({"env": e, "controller": c}, p, controller=({"delta": 0.05} if c == "smpc"
                                                                          else _fixed(0.0)))
                         for e, p in env.items() for c in ("smpc", "deterministic"))
                   # the paper's deterministic peer proper: the nonlinear distance constraint solved
                   # by sequential convex programming to convergence within each step
                   + tuple(_s({"env": e, "controller": "deterministic-scp"}, p,
                              controller={**_fixed(0.0), "linearization": "converged"}) for e, p in env.items())),
        Experiment("covariance-sweep", "Fig. 9-11: true covariance 1, delta 0.15, the controller's fixed "
                   "covariance parameter swept",
                   tuple(_s({"covariance": c}, controller={"delta": 0.15, **_fixed(c)})
                         for c in (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)),
                   paper={json.dumps({"covariance": 0.0}): "~19 collisions", json.dumps({"covariance": 2.0}): "2",
                          json.dumps({"covariance": 4.0}): "goal not reached"}),
        Experiment("tolerance-sweep", "Fig. 12-14: delta swept, " + ("the paper's fixed covariance 1" if fixed
                                                                    else "the tracker's covariance"),
                   tuple(_s({"delta": d, "covariance": "fixed" if fixed else "tracker"}, controller=tol_ctl(d))
                         for d in deltas),
                   paper={json.dumps({"covariance": "fixed" if fixed else "tracker", "delta": d}, sort_keys=True): v
                          for d, v in ((0.35, "14"), (0.25, "6"), (0.05, "1"))}),
        Experiment("chance-validity", "the frequency with which the true obstacle violates an active "
                   "(tight) half-space, against delta; the true covariance given, and the tracker's",
                   tuple(_s({"delta": d, "predictions": p}, controller={"delta": d}, sim={"predictions": p})
                         for p in ("truth", "tracker") for d in (0.35, 0.15, 0.05))),
        Experiment("linearization", "the half-spaces' point: the current position (the paper's) against the "
                   "previous plan shifted",
                   tuple(_s({"delta": d, "linearization": lin}, controller={"delta": d, "linearization": lin})
                         for d in (0.35, 0.15, 0.05) for lin in ("current", "plan"))),
        Experiment("tracker-covariance", "what the controller is told: the true means and covariances, the "
                   "tracker's, or the last noisy detection as the mean (delta 0.05)",
                   tuple(_s({"predictions": p}, controller={"delta": 0.05}, sim={"predictions": p})
                         for p in ("truth", "tracker", "detections"))),
        Experiment("crossing", "obstacles on constant-velocity paths timed to cross the drone's (up to "
                   "1 m/s), the tracker's constant-velocity model",
                   tuple(_s({"env": e}, p, controller={}, tracker={"model": "constant_velocity"}, edit="crossing")
                         for e, p in env.items())
                   # the default controller (per-obstacle budget) with the IMM tracker (env1 and env2
                   # share the mission line, so with only the crossing obstacles they are one flight)
                   + tuple(_s({"env": "env1", "tracker": "auto", "risk": r}, env["env1"],
                              controller={"risk": r}, tracker={"model": "auto"}, edit="crossing")
                           for r in ("obstacle", "flight"))
                   # the default since the gap floor: the flight budget with it
                   + (_s({"env": "env1", "tracker": "auto", "risk": "flight", "gap": 2.0}, env["env1"],
                         controller={"risk": "flight", "risk_gap_width_m": 2.0}, tracker={"model": "auto"},
                         edit="crossing"),
                      # the default since the reference's cross-track clamp (and the hard speed as a norm)
                      _s({"env": "env1", "tracker": "auto", "risk": "flight", "gap": 2.0, "cross_track": 1.0},
                         env["env1"], controller={**DEFAULT_SINCE_CLAMP, "risk": "flight", "risk_gap_width_m": 2.0},
                         tracker={"model": "auto"}, edit="crossing")),
                   seeds=300),
        Experiment("risk-budget", "the per-obstacle risk budget (the probability of a collision step per "
                   "obstacle passed, allocated over its boundary stages) against uniform per-stage deltas, "
                   "environment 1 with the paper's obstacles",
                   tuple(_s({"risk": "stage", "value": d}, controller={"delta": d}) for d in (0.15, 0.05, 0.01, 0.003))
                   + tuple(_s({"risk": "obstacle", "value": b}, controller={"risk": "obstacle", "risk_per_obstacle": b,
                                                                            "delta": 0.5})
                           for b in (1.0, 0.1, 0.01, 0.001))
                   + tuple(_s({"risk": "flight", "value": b}, controller={"risk": "flight", "risk_per_flight": b,
                                                                          "delta": 0.5})
                           for b in (1.0, 0.1, 0.01, 0.001))
                   + (_s({"risk": "stage", "value": 0.001}, controller={"delta": 0.001}),)),
        # the risk-time chart again at the current default (the reference's cross-track clamp,
        # the hard speed as a norm; the flight budget with its gap floor)
        Experiment("risk-time", "uniform per-stage deltas against flight budgets at the current default, "
                   "environment 1",
                   tuple(_s({"risk": "stage", "value": d}, controller={**DEFAULT_SINCE_CLAMP, "delta": d})
                         for d in (0.15, 0.05, 0.01, 0.003, 0.001, 0.0003))
                   + tuple(_s({"risk": "flight", "value": b},
                              controller={**DEFAULT_SINCE_CLAMP, "risk": "flight", "risk_per_flight": b, "delta": 0.5,
                                          "risk_gap_width_m": 2.0})
                           for b in (1.0, 0.1, 0.01, 0.001)),
                   seeds=20),
        Experiment("risk-headline", "the flight budget 0.01 and the per-obstacle budget 0.01 against the default "
                   "uniform delta 0.05, many seeds",
                   (_s({"risk": "stage", "value": 0.05}, controller={"delta": 0.05}),
                    _s({"risk": "obstacle", "value": 0.01}, controller={"risk": "obstacle", "risk_per_obstacle": 0.01,
                                                                         "delta": 0.5}),
                    _s({"risk": "flight", "value": 0.01}, controller={"risk": "flight", "risk_per_flight": 0.01,
                                                                       "delta": 0.5}),
                    # the same budget on environment 2 (more obstacles on the line): the promise is the flight's
                    _s({"risk": "flight", "value": 0.01, "env": "env2"}, "scenarios/env2.toml",
                       controller={"risk": "flight", "risk_per_flight": 0.01, "delta": 0.5}),
                    _s({"risk": "stage", "value": 0.05, "env": "env2"}, "scenarios/env2.toml",
                       controller={"delta": 0.05}),
                    _s({"risk": "obstacle", "value": 0.01, "env": "env2"}, "scenarios/env2.toml",
                       controller={"risk": "obstacle", "risk_per_obstacle": 0.01, "delta": 0.5}),
                    # the plan allowed the whole budget (no reserve): its ledger against the realized count
                    _s({"risk": "flight", "value": 0.01, "reserve": 0.0},
                       controller={"risk": "flight", "risk_per_flight": 0.01, "delta": 0.5, "risk_reserve": 0.0}),
                    # the horizontal speed bounded as a norm (an 8-sided polygon), not only per axis
                    _s({"risk": "stage", "value": 0.05, "speed": "norm"},
                       controller={"delta": 0.05, "bounds.speed_polygon_sides": 8}),
                    _s({"risk": "flight", "value": 0.01, "speed": "norm"},
                       controller={"risk": "flight", "risk_per_flight": 0.01, "delta": 0.5,
                                   "bounds.speed_polygon_sides": 8}))
                   # a row the vehicle is already past asks the plan to leave it at 2 m/s^2
                   # (recovery_acc_m_s2), instead of at once and, by the obstacle's one slack, never
                   + tuple(_s({"risk": r, "value": v, "recovery": 2.0, **({"env": e} if e != "env1" else {})}, p,
                              controller={"risk": r, **({"delta": v} if r == "stage" else
                                                        {f"risk_per_{r}": v, "delta": 0.5}),
                                          "recovery_acc_m_s2": 2.0})
                           for e, p in env.items() for r, v in (("stage", 0.05), ("obstacle", 0.01), ("flight", 0.01)))
                   # the flight budget with a gap's floor: no back-off so wide that it closes the gap
                   # between two obstacles (a 2 m strip kept, risk_gap_width_m)
                   + tuple(_s({"risk": "flight", "value": 0.01, "gap": 2.0, **({"env": e} if e != "env1" else {})}, p,
                              controller={"risk": "flight", "risk_per_flight": 0.01, "delta": 0.5,
                                          "risk_gap_width_m": 2.0})
                           for e, p in env.items())
                   # the default since the reference's cross-track clamp (and the hard speed as a norm),
                   # against delta 0.05 with the same clamp
                   + tuple(_s({"risk": r, "value": v, **({"gap": 2.0} if r == "flight" else {}), "cross_track": 1.0,
                               **({"env": e} if e != "env1" else {})}, p,
                              controller={**DEFAULT_SINCE_CLAMP, **(
                                  {"risk": "flight", "risk_per_flight": v, "delta": 0.5, "risk_gap_width_m": 2.0}
                                  if r == "flight" else {"delta": v})})
                           for e, p in env.items() for r, v in (("flight", 0.01), ("stage", 0.05))),
                   seeds=300),
        Experiment("model", "the attitude prediction model against the full (12-state) one",
                   tuple(_s({"model": m}, controller={"model": m}) for m in ("attitude", "full"))),
    ]
    return {e.name: e for e in out}


# --- scenario edits -----------------------------------------------------------------------
def crossing(sc: Scenario) -> Scenario:
    """Four obstacles on constant-velocity paths that cross the mission's line where the drone
    gets there: each starts beside the path at the distance it covers at up to 1 m/s by the
    drone's arrival, alternately from either side."""
    start = np.asarray(sc.vehicle.start_enu_m, float)
    mission = Mission(sc.mission, start)
    obs = []
    for i, frac in enumerate((0.25, 0.45, 0.65, 0.85)):
        t_cross = frac * mission.duration_s
        p = mission.sample(np.array([t_cross])).pos_enu_m[0, :2]
        d = mission.direction_xy(t_cross)
        normal = np.array([-d[1], d[0]]) * (1.0 if i % 2 == 0 else -1.0)
        speed = 0.6 + 0.4 * (i % 2)                                   # 0.6 and 1.0 m/s
        c0 = p + normal * speed * (t_cross + 3.0)                     # + the take-off
        obs.append(ObstacleSpec(id=f"x{i + 1}", center_enu_m=(float(c0[0]), float(c0[1])), radius_m=2.0,
                                motion="constant_velocity",
                                velocity_enu_m_s=(float(-normal[0] * speed), float(-normal[1] * speed)),
                                accel_noise_m_s2=0.05, max_speed_m_s=1.0))
    return replace(sc, obstacles=tuple(obs))


EDITS: dict[str, Callable[[Scenario], Scenario]] = {"crossing": crossing}


# --- one flight ------------------------------------------------------------------------------
def _section(cls: type, pairs: Iterable[tuple[str, Any]], where: str) -> Any:
    from smpc_offboard.contracts.tomlconf import set_dotted

    data: dict[str, Any] = {}
    for k, v in pairs:
        set_dotted(data, _GROUPED.get(k, k) if cls is ControllerConfig else k, v)
    return load_section(cls, data, where, "experiment")


# the recorded rows' flat controller keys, by their [controller.*] tables since the redesign
_GROUPED = {"risk": "risk.mode", "delta": "risk.delta", **{f"risk_{k}": f"risk.{k}" for k in (
    "per_obstacle", "per_flight", "reserve", "corridor_m", "initial_boundary_s", "flight_encounter_s", "gap_width_m")},
    **{k: f"obstacles.{k}" for k in ("r_safe_m", "covariance_source", "fixed_covariance_m2", "linearization",
                                     "scp_max_iterations", "scp_tolerance_m", "dead_ahead_min_angle_deg",
                                     "side_hysteresis_m", "recovery_acc_m_s2")},
    "reference_lead_s": "reference.lead_s", "reference_cross_track_max_m": "reference.cross_track_max_m"}


BASELINE: tuple[tuple[str, Any], ...] = (("risk", "stage"), ("risk_gap_width_m", 0.0),
                                         ("hard_limits.horizontal_speed", "axis"),
                                         ("reference_cross_track_max_m", 0.0))


def fly_setting(setting: Setting, seed: int) -> Flight:
    """One seeded flight of a setting (tools.sim.fly), configured as the recorded rows were."""
    from tools.sim import SimOptions, fly

    sc = load_scenario(REPO_ROOT / setting.scenario)
    if setting.edit:
        sc = EDITS[setting.edit](sc)
    # the paper's per-stage risk, no gap floor (risk = flight before it existed), the hard
    # speed per axis (before the norm) and no cross-track clamp of the reference, unless a
    # setting says otherwise, whatever the defaults are: recorded rows stay reproducible
    ctl = _section(ControllerConfig, (*BASELINE, *setting.controller), "controller")
    trk = _section(TrackerConfig, setting.tracker, "tracker")
    return fly(sc, ctl, SimOptions(seed=seed, **dict(setting.sim)), trk)


def run_one(setting: Setting, seed: int) -> dict[str, Any]:
    """One seeded flight of a setting: its summary (tools.sim), the label and the seed."""
    fl = fly_setting(setting, seed)
    s = fl.summary()
    return {"key": setting.key, "label": dict(setting.label), "seed": seed, "wall_s": round(fl.wall_s, 3),
            **{k: (v.item() if hasattr(v, "item") else v) for k, v in s.items()}}


# --- running a sweep ---------------------------------------------------------------------------
def done_seeds(path: Path) -> dict[str, dict[int, dict[str, Any]]]:
    """What a JSONL file already holds: key -> seed -> result (a torn last line is ignored)."""
    out: dict[str, dict[int, dict[str, Any]]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        out.setdefault(r["key"], {})[int(r["seed"])] = r
    return out


def _local(tasks: list[tuple[Setting, int]], workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        for s, seed in tasks:
            yield run_one(s, seed)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers) as ex:
        futs = [ex.submit(run_one, s, seed) for s, seed in tasks]
        for f in as_completed(futs):
            yield f.result()


def _dask(tasks: list[tuple[Setting, int]], address: Any) -> Iterator[dict[str, Any]]:
    from dask.distributed import Client, as_completed

    client = address if hasattr(address, "submit") else Client(address)
    try:
        futs = [client.submit(run_one, s, seed, pure=False) for s, seed in tasks]
        for f in as_completed(futs):
            yield f.result()
    finally:
        if client is not address:
            client.close()


def run(exp: Experiment, seeds: int, out: Path, workers: int | None = None, scheduler: Any = None,
        progress: bool = True, first_seed: int = 1) -> list[dict[str, Any]]:
    """Run what is missing of `seeds` seeds per setting, appending each result as it comes;
    return every result of these seeds (old and new)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    have = done_seeds(out)
    wanted = range(first_seed, first_seed + seeds)
    tasks = [(s, seed) for seed in wanted for s in exp.settings if seed not in have.get(s.key, {})]
    bar: Any = None
    if progress and tasks:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=exp.name, unit="flight", file=sys.stderr, smoothing=0.1)
    stream = _dask(tasks, scheduler) if scheduler is not None else _local(tasks, workers or os.cpu_count() or 1)
    torn = out.exists() and out.stat().st_size > 0 and not out.read_bytes().endswith(b"\n")
    with out.open("a") as fh:
        if torn:  # an interrupted write: its line stays unreadable, the next one starts afresh
            fh.write("\n")
        for r in stream:
            rec = {"experiment": exp.name, **r}
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            have.setdefault(rec["key"], {})[int(rec["seed"])] = json.loads(json.dumps(rec))  # as it reads back
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return [have[s.key][seed] for s in exp.settings for seed in wanted if seed in have.get(s.key, {})]


# --- summaries ---------------------------------------------------------------------------------
def summarize(exp: Experiment, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One object per setting: the swept values, the seeds and the figures with intervals."""
    rows = []
    for s in exp.settings:
        rs = sorted((r for r in results if r["key"] == s.key), key=lambda r: r["seed"])
        if not rs:
            continue
        n = len(rs)
        coll = [int(r["collisions"]) for r in rs]
        free = sum(c == 0 for c in coll)
        goals = [r for r in rs if r["goal_reached"]]
        row: dict[str, Any] = {**dict(s.label), "seeds": n, "collisions_mean": round(float(np.mean(coll)), 4),
                               "collisions_ci95": [round(v, 4) for v in stats.counts_ci(coll)],
                               "collision_free_rate": round(free / n, 4),
                               "collision_free_ci95": [round(v, 4) for v in stats.clopper_pearson(free, n)],
                               "goal_rate": round(len(goals) / n, 4),
                               "goal_ci95": [round(v, 4) for v in stats.clopper_pearson(len(goals), n)],
                               "min_clearance_m": round(min(float(r["min_clearance_m"]) for r in rs), 3),
                               "min_clearance_median_m": round(float(np.median([r["min_clearance_m"] for r in rs])), 3),
                               "time_to_goal_s": (round(float(np.mean([r["goal_time_s"] for r in goals])), 2)
                                                  if goals else None),
                               "time_to_goal_ci95": ([round(v, 2) for v in stats.bootstrap_mean_ci(
                                   [r["goal_time_s"] for r in goals])] if goals else None),
                               "max_speed_m_s": round(max(float(r["max_speed_m_s"]) for r in rs), 3),
                               # the worst over seeds grows with their number: the median compares rows
                               "max_speed_median_m_s": round(float(np.median([r["max_speed_m_s"] for r in rs])), 3),
                               "boundary_s_mean": round(float(np.mean([r["boundary_ticks"] for r in rs])) / 50.0, 2),
                               "sim_speed_x": round(float(np.mean([r["sim_speed_x"] for r in rs])), 2)}
        tight = [int(r.get("rows_tight", 0)) for r in rs]
        if sum(tight):
            f, lo, hi = stats.clustered_ratio_ci([int(r.get("rows_violated", 0)) for r in rs], tight)
            row["violation_rate"], row["violation_ci95"] = round(f, 4), [round(lo, 4), round(hi, 4)]
            row["tight_stages"] = sum(tight)
        spent = [float(r["risk_spent"]) for r in rs if r.get("risk_spent")]
        if spent:  # risk = flight: the controller's own expected collision steps (its ledger)
            row["risk_spent_mean"] = round(float(np.mean(spent)), 5)
        if s.key in exp.paper:
            row["paper"] = exp.paper[s.key]
        rows.append(row)
    return rows


def markdown(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    swept = list(dict.fromkeys(k for st in exp.settings for k, _ in st.label))  # every label's keys, in order
    cols = swept + ["seeds", "collisions/flight [95 %]", "collision-free", "goal", "time to goal s",
                    "min clearance m (worst / median)", "max speed m/s (worst / median)"]
    if any("violation_rate" in r for r in rows):
        cols.append("violation of tight rows [95 %]")
    if any("risk_spent_mean" in r for r in rows):
        cols.append("ledger/flight")   # the controller's own expected collision steps (rows flown since it exists)
    if any("paper" in r for r in rows):
        cols.append("paper")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lo, hi = r["collisions_ci95"]
        cells = [str(r.get(k, "-")) for k in swept] + [
            str(r["seeds"]), f"{r['collisions_mean']:.3g} [{lo:.3g}, {hi:.3g}]",
            f"{100 * r['collision_free_rate']:.0f} %", f"{100 * r['goal_rate']:.0f} %",
            "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.1f}",
            f"{r['min_clearance_m']:.2f} / {r['min_clearance_median_m']:.2f}",
            f"{r['max_speed_m_s']:.2f} / {r['max_speed_median_m_s']:.2f}"]
        if "violation of tight rows [95 %]" in cols:
            cells.append(f"{r['violation_rate']:.3f} [{r['violation_ci95'][0]:.3f}, {r['violation_ci95'][1]:.3f}]"
                         if "violation_rate" in r else "-")
        if "ledger/flight" in cols:
            cells.append(f"{r['risk_spent_mean']:.3g}" if "risk_spent_mean" in r else "-")
        if "paper" in cols:
            cells.append(r.get("paper", ""))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(exp: Experiment, rows: list[dict[str, Any]], path: Path) -> None:
    """The experiment's chart: the risk-time chart for the risk budget (collision steps per
    flight against time to goal, uniform deltas as a curve, budgets as points), else
    collision steps per flight per setting with their intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    if exp.name.startswith("risk"):
        floor = 1e-3
        names = {"stage": "uniform delta (per stage)", "obstacle": "budget per obstacle", "flight": "budget per flight"}
        for kind, style in (("stage", "o-"), ("obstacle", "s"), ("flight", "D")):
            rs = sorted((r for r in rows if r["risk"] == kind and r["time_to_goal_s"] is not None),
                        key=lambda r: r["time_to_goal_s"])
            if not rs:
                continue
            x = [r["time_to_goal_s"] for r in rs]
            y = [max(r["collisions_mean"], floor) for r in rs]
            err = [[max(y_ - max(r["collisions_ci95"][0], floor), 0) for y_, r in zip(y, rs, strict=True)],
                   [max(r["collisions_ci95"][1] - y_, 0) for y_, r in zip(y, rs, strict=True)]]
            ax.errorbar(x, y, yerr=err, fmt=style, capsize=3, label=names[kind])
            for xi, yi, r in zip(x, y, rs, strict=True):
                ax.annotate(f"{r['value']:g}", (xi, yi), textcoords="offset points", xytext=(5, 4), fontsize=8)
        ax.set_yscale("log")
        ax.set_xlabel("time to goal [s] (mean over seeds)")
        ax.set_ylabel("collision steps per flight (95 % interval)")
        ax.set_title(f"{exp.name}: risk against time (points at {floor:g} had none)", fontsize=10)
        ax.legend(fontsize=8)
    else:
        swept = list(dict.fromkeys(k for st in exp.settings for k, _ in st.label))
        labels = [", ".join(f"{r[k]}" for k in swept if k in r) for r in rows]
        y = [r["collisions_mean"] for r in rows]
        err = [[y_ - r["collisions_ci95"][0] for y_, r in zip(y, rows, strict=True)],
               [r["collisions_ci95"][1] - y_ for y_, r in zip(y, rows, strict=True)]]
        ax.bar(range(len(rows)), y, yerr=err, capsize=3, color="tab:blue", alpha=0.8)
        ax.set_xticks(range(len(rows)), labels, rotation=20, fontsize=8)
        ax.set_xlabel(", ".join(swept))
        ax.set_ylabel("collision steps per flight (95 % interval)")
        ax.set_title(f"{exp.name} ({rows[0]['seeds'] if rows else 0} seeds per setting)", fontsize=10)
        for i, r in enumerate(rows):
            ax.annotate(f"goal {100 * r['goal_rate']:.0f} %", (i, y[i]), textcoords="offset points", xytext=(0, 3),
                        ha="center", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", help="an experiment (`list` names them)")
    ap.add_argument("--seeds", type=int, help="seeds per setting (default: the experiment's)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    ap.add_argument("--scheduler", help="a Dask distributed scheduler address, e.g. tcp://10.0.0.5:8786")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder of the JSONL files")
    ap.add_argument("--fixed", action="store_true", help="tolerance-sweep: the paper's fixed covariance 1")
    ap.add_argument("--json", action="store_true", help="one JSON object per setting")
    ap.add_argument("--markdown", action="store_true", help="the results table (from what the JSONL holds)")
    ap.add_argument("--plot", type=Path, metavar="PNG", help="the experiment's chart (from what the JSONL holds)")
    ap.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                    help="only the settings whose label has KEY=VALUE (repeatable), e.g. --where tracker=auto")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def select(exp: Experiment, where: list[str]) -> Experiment:
    """The experiment with only the settings whose labels match every KEY=VALUE."""
    want = []
    for w in where:
        k, sep, v = w.partition("=")
        if not sep:
            raise SystemExit(f"tools.experiments: --where wants KEY=VALUE, got {w!r}")
        want.append((k, v))
    keep = tuple(s for s in exp.settings if all(str(dict(s.label).get(k)) == v for k, v in want))
    if not keep:
        raise SystemExit(f"tools.experiments: no setting of {exp.name} matches {' '.join(where)}")
    return replace(exp, settings=keep)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    exps = experiments(fixed=a.fixed)
    if a.name == "list":
        for e in exps.values():
            print(f"{e.name:20s} {len(e.settings)} settings x {e.seeds} seeds: {e.about}")
        return 0
    if a.name not in exps:
        print(f"tools.experiments: unknown experiment {a.name!r}; one of: {', '.join(exps)}", file=sys.stderr)
        return 2
    exp = select(exps[a.name], a.where) if a.where else exps[a.name]
    stem = exp.name + ("-fixed" if a.fixed and exp.name == "tolerance-sweep" else "")
    path = a.out / f"{stem}.jsonl"
    seeds = a.seeds or exp.seeds
    if a.markdown or a.plot:
        have = done_seeds(path)
        results = [r for s in exp.settings for r in have.get(s.key, {}).values()]
    else:
        results = run(exp, seeds, path, a.workers, a.scheduler, progress=not a.no_progress, first_seed=a.first_seed)
    rows = summarize(exp, results)
    if a.plot:
        plot(exp, rows, a.plot)
    if a.markdown:
        print(markdown(exp, rows))
    elif a.plot:
        print(a.plot)
    elif a.json:
        for r in rows:
            print(json.dumps(r), flush=True)
    else:
        for r in rows:
            lo, hi = r["collisions_ci95"]
            keys = {k for st in exp.settings for k, _ in st.label}
            label = ", ".join(f"{k} {v}" for k, v in r.items() if k in keys)
            print(f"{label}: {r['seeds']} seeds, collisions/flight {r['collisions_mean']:.3g} [{lo:.3g}, {hi:.3g}], "
                  f"collision-free {100 * r['collision_free_rate']:.0f} %, goal {100 * r['goal_rate']:.0f} %, "
                  f"time to goal {r['time_to_goal_s']} s, min clearance {r['min_clearance_m']} m"
                  + (f", violation {r['violation_rate']:.3f} {r['violation_ci95']}" if "violation_rate" in r else ""))
    if not math.isfinite(sum(r["seeds"] for r in rows) if rows else 0):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
