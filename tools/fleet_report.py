"""The fleet experiments' figures (tools.experiments with a fleet plan): one row per setting.

Per row, over its flights (seeds): vehicle-vehicle collision steps per flight (exact Poisson
when most flights have none: with none in n flights, the 95 % upper bound is 3.69 / n), the
flights with one; the fleet's goal (every vehicle at its goal, Clopper-Pearson); obstacle
collision steps per vehicle and flight; the least separation and clearance; the ledger (each
vehicle's own expected collision steps, obstacles and vehicles together: the flight budget's
use). Time to goal against solo: each vehicle's time divided by its time alone in the same
world and seed (the experiment's `solo` setting with the same vehicles), the median over
vehicles and flights, the worst, and the share within 1.2.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from tools import stats
from tools.experiment_report import ci_text, md_table, share

if TYPE_CHECKING:
    from tools.experiments import Experiment, Setting

WITHIN = 1.2   # the "within 20 % of its solo time"


def _r(x: Any, n: int = 4) -> float:
    return round(float(x), n)


def _solo_of(s: Setting, settings: tuple[Setting, ...]) -> Setting | None:
    """The solo setting flying the same vehicles in the same world (None if the experiment has none)."""
    assert s.fleet is not None
    for o in settings:
        f = o.fleet
        if (f is not None and f.solo and o.world == s.world and f.vehicles == s.fleet.vehicles
                and f.obstacles == s.fleet.obstacles and f.circle_radius_m == s.fleet.circle_radius_m):
            return o
    return None


def time_ratios(rs: list[dict[str, Any]], solo: dict[int, dict[str, Any]]) -> list[float]:
    """Each vehicle's time to goal over its solo time, same seed (a vehicle that missed its goal: inf)."""
    out = []
    for r in rs:
        ref = solo.get(int(r["seed"]))
        if ref is None:
            continue
        for mine, alone in zip(r["per_vehicle"], ref["per_vehicle"]):
            if alone["goal_time_s"] is None:
                continue
            out.append(float("inf") if mine["goal_time_s"] is None else mine["goal_time_s"] / alone["goal_time_s"])
    return out


def figures(rs: list[dict[str, Any]], ratios: list[float]) -> dict[str, Any]:
    n = len(rs)
    vv = [int(r["vv_collisions"]) for r in rs]
    goals = sum(bool(r["goal_reached"]) for r in rs)
    per_vehicle = [int(v["collisions"]) for r in rs for v in r["per_vehicle"]]
    spent = [float(v["risk_spent"]) for r in rs for v in r["per_vehicle"]]
    row: dict[str, Any] = {
        "seeds": n, "vehicles": rs[0]["vehicles"],
        "vv_collisions_mean": _r(np.mean(vv)), "vv_collisions_ci95": [_r(v) for v in stats.counts_ci(vv)],
        "vv_flights": sum(c > 0 for c in vv),
        "goal_rate": _r(goals / n), "goal_ci95": [_r(v) for v in stats.clopper_pearson(goals, n)],
        "collisions_mean": _r(np.mean(per_vehicle)),
        "collisions_ci95": [_r(v) for v in stats.counts_ci(per_vehicle)],
        "min_separation_m": _r(min(float(r["min_separation_m"]) for r in rs), 3),
        "min_clearance_m": _r(min(float(r["min_clearance_m"]) for r in rs), 3),
        "risk_spent_median": _r(np.median(spent), 5), "risk_spent_max": _r(max(spent), 5),
        "goal_time_max_median_s": _r(np.median([r["goal_time_max_s"] or np.nan for r in rs]), 2),
    }
    if ratios:
        a = np.asarray(ratios)
        row.update({"time_ratio_median": _r(np.median(a), 3), "time_ratio_max": _r(np.max(a), 3),
                    "time_within_rate": _r(np.mean(a <= WITHIN))})
    return row


def summarize(exp: Experiment, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One object per setting: its label, the flights, the figures with intervals."""
    rows = []
    for s in exp.settings:
        rs = sorted((r for r in results if r["key"] == s.key), key=lambda r: r["seed"])
        if not rs:
            continue
        assert s.fleet is not None
        ref = _solo_of(s, exp.settings) if not s.fleet.solo else None
        solo = {int(r["seed"]): r for r in results if ref is not None and r["key"] == ref.key}
        rows.append({**dict(s.label), "delay_s": s.fleet.delay_s, "loss": s.fleet.loss,
                     "non_cooperating": s.fleet.non_cooperating, "solo": s.fleet.solo,
                     **figures(rs, time_ratios(rs, solo))})
    return rows


def _name(r: dict[str, Any]) -> str:
    return str(r.get("variant", ""))


def markdown(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    cols = ["variant", "vehicles", "delay s", "loss", "not cooperating", "flights",
            "vehicle-vehicle collision steps/flight [95 %]", "flights with one", "goal (all vehicles)",
            "obstacle collision steps/vehicle [95 %]", "least separation m", "least obstacle clearance m",
            "ledger/vehicle (median / worst)", f"time / solo (median / worst / within {WITHIN:g})"]
    lines = []
    for r in rows:
        ratio = ("-" if "time_ratio_median" not in r else
                 f"{r['time_ratio_median']:.2f} / {r['time_ratio_max']:.2f} / {share(r['time_within_rate'])}")
        lines.append([_name(r), str(r["vehicles"]), "-" if r["solo"] else f"{r['delay_s']:g}",
                      "-" if r["solo"] else f"{r['loss']:g}", str(r["non_cooperating"]), str(r["seeds"]),
                      "-" if r["solo"] else ci_text(r["vv_collisions_mean"], r["vv_collisions_ci95"]),
                      "-" if r["solo"] else str(r["vv_flights"]),
                      share(r["goal_rate"]), ci_text(r["collisions_mean"], r["collisions_ci95"]),
                      "-" if r["solo"] else f"{r['min_separation_m']:.2f}", f"{r['min_clearance_m']:.2f}",
                      f"{r['risk_spent_median']:.3g} / {r['risk_spent_max']:.3g}", ratio])
    return md_table(cols, lines)


def line(exp: Experiment, r: dict[str, Any]) -> str:
    lo, hi = r["vv_collisions_ci95"]
    return (f"{_name(r)}: {r['seeds']} flights of {r['vehicles']}, vehicle-vehicle steps/flight "
            f"{r['vv_collisions_mean']:.3g} [{lo:.3g}, {hi:.3g}] ({r['vv_flights']} flights), goal "
            f"{share(r['goal_rate'])}, obstacle steps/vehicle {r['collisions_mean']:.3g}, least separation "
            f"{r['min_separation_m']} m" + (f", time/solo {r['time_ratio_median']} (worst {r['time_ratio_max']})"
                                            if "time_ratio_median" in r else ""))


def plot(exp: Experiment, rows: list[dict[str, Any]], path: Any) -> None:
    raise SystemExit("tools.experiments: the fleet experiments have tables, no chart")
