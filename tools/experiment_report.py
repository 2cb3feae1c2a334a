"""The experiments' figures: one row per setting (or per variant, pooled over generated
worlds), with intervals (tools.stats); for the random worlds the collisions by cause, the
missed goals and the path's cusps; for every flight-budget row the ledger against the count.

Collision steps per flight and their intervals are `stats.counts_ci` (exact Poisson when
most flights have none); shares are Clopper-Pearson; times a bootstrap over flights. By
cause, a step inside two obstacles counts for each, so the causes may sum to more than the
flights' collision steps.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tools import stats

if TYPE_CHECKING:
    from smpc_offboard.contracts.scenario import Scenario
    from tools.experiments import Experiment, Setting

MOTIONS = ("gaussian", "random_walk", "constant_velocity", "static")
PLACES = ("take-off", "transfer", "leg", "corner", "goal")
LISTED = 30   # missed goals listed per row at most



def share(rate: float) -> str:
    """A rate as a percentage that never rounds to 100 % or 0 % unless it is (598 of 600 is 99.7 %)."""
    pct = 100.0 * rate
    return f"{pct:.0f} %" if pct in (0.0, 100.0) or 1.0 <= pct <= 99.0 else f"{pct:.1f} %"

def _r(x: Any, n: int = 4) -> float:
    return round(float(x), n)


def groups(exp: Experiment) -> list[tuple[dict[str, Any], list[Setting]]]:
    """The rows: each setting, or the settings that share the label keys `exp.rows`."""
    if exp.rows is None:
        return [(dict(s.label), [s]) for s in exp.settings]
    out: dict[tuple[Any, ...], tuple[dict[str, Any], list[Setting]]] = {}
    for s in exp.settings:
        lab = dict(s.label)
        out.setdefault(tuple(lab.get(k) for k in exp.rows), ({k: lab.get(k) for k in exp.rows}, []))[1].append(s)
    return list(out.values())


def finished(r: dict[str, Any]) -> bool:
    """The goal as the daemon's procedure declares it: a flight that only passed through the
    goal's sphere (waiting beside a covered goal, say) has no goal time and did not finish."""
    return bool(r["goal_reached"]) and r.get("goal_time_s") is not None


def figures(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The usual figures of a set of flights."""
    n = len(rs)
    coll = [int(r["collisions"]) for r in rs]
    free = sum(c == 0 for c in coll)
    goals = [r for r in rs if finished(r)]
    times = [r["goal_time_s"] for r in goals]
    return {"seeds": n, "collisions_mean": _r(np.mean(coll)), "collisions_ci95": [_r(v) for v in stats.counts_ci(coll)],
            "worst_flight_collisions": max(coll),
            "collision_free_rate": _r(free / n), "collision_free_ci95": [_r(v) for v in stats.clopper_pearson(free, n)],
            "goal_rate": _r(len(goals) / n), "goal_ci95": [_r(v) for v in stats.clopper_pearson(len(goals), n)],
            "min_clearance_m": _r(min(float(r["min_clearance_m"]) for r in rs), 3),
            "min_clearance_median_m": _r(np.median([r["min_clearance_m"] for r in rs]), 3),
            "time_to_goal_s": _r(np.mean(times), 2) if goals else None,
            "time_to_goal_ci95": [_r(v, 2) for v in stats.bootstrap_mean_ci(times)] if goals else None,
            "max_speed_m_s": _r(max(float(r["max_speed_m_s"]) for r in rs), 3),
            # the worst over seeds grows with their number: the median compares rows
            "max_speed_median_m_s": _r(np.median([r["max_speed_m_s"] for r in rs]), 3),
            "boundary_s_mean": _r(np.mean([r["boundary_ticks"] for r in rs]) / 50.0, 2),
            "sim_speed_x": _r(np.mean([r["sim_speed_x"] for r in rs]), 2)}


def shortest_way_s(sc: Scenario, r_safe_m: float) -> float:
    """What the mission needs at least, as a time: the climb at the take-off speed, then the
    shortest way at the mission's speed through its waypoints (one inside an obstacle moved to
    the nearest free point) round every obstacle where it starts, each a disk of its radius
    plus r_safe (tools.worlds.nominal_time_s with the obstacles in the way; it, where there is
    no way through)."""
    from smpc_offboard.core.control.guide import GuideObstacle, free_point, shortest_leg
    from tools.worlds import nominal_time_s

    disks = [GuideObstacle(o.id, np.asarray(o.center_enu_m, float), o.radius_m + r_safe_m)
             for o in sc.obstacles]
    pts = np.asarray(sc.mission.waypoints_enu_m, float)
    way, a = 0.0, pts[0, :2]
    for z0, wp in zip(pts[:-1, 2], pts[1:]):
        b = free_point(wp[:2], disks)[0]
        leg = shortest_leg(a, b, disks, 24)
        if leg is None:
            return nominal_time_s(sc)
        way += math.hypot(float(np.sum(np.hypot(*np.diff(leg, axis=0).T))), float(wp[2] - z0))  # a climb, too
        a = b
    return (pts[0, 2] - sc.vehicle.start_enu_m[2]) / sc.mission.takeoff_speed_m_s + way / sc.mission.speed_m_s


def time_ratio(rs: list[dict[str, Any]], settings: list[Setting]) -> dict[str, Any]:
    """Time to goal over the mission's nominal time (tools.worlds.nominal_time_s: the climb,
    then the path at the mission's speed), and over its shortest way round the obstacles
    (shortest_way_s), over the flights that reached their goal; and how much longer the
    shortest way is than the nominal path (the world's share of the time)."""
    from tools.worlds import nominal_time_s

    paths = [s for s in settings if s.scenario.mission.kind in ("line", "waypoints")]
    nominal = {s.key: nominal_time_s(s.scenario) for s in paths}
    ratios = [r["goal_time_s"] / nominal[r["key"]] for r in rs if finished(r) and r["key"] in nominal]
    if not ratios:
        return {}
    out = {"time_ratio_median": _r(np.median(ratios), 3), "time_ratio_p90": _r(np.quantile(ratios, 0.9), 3)}
    if any(s.scenario.mission.kind == "waypoints" for s in paths):
        way = {s.key: shortest_way_s(s.scenario, s.controller.obstacles.r_safe_m) for s in paths}
        free = [r["goal_time_s"] / way[r["key"]] for r in rs if finished(r) and r["key"] in way]
        out.update({"time_way_median": _r(np.median(free), 3), "time_way_p90": _r(np.quantile(free, 0.9), 3),
                    "way_nominal_median": _r(np.median([way[k] / nominal[k] for k in way]), 3)})
    return out


def validity(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """How often the true obstacle violated a tight row, pooled over stages, clustered by flight."""
    tight = [int(r.get("rows_tight", 0)) for r in rs]
    if not sum(tight):
        return {}
    f, lo, hi = stats.clustered_ratio_ci([int(r.get("rows_violated", 0)) for r in rs], tight)
    return {"violation_rate": _r(f), "violation_ci95": [_r(lo), _r(hi)], "tight_stages": sum(tight)}


def ledger(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The controller's expected collision steps (risk = flight) against the counted ones."""
    led = stats.ledger([float(r.get("risk_spent", 0.0)) for r in rs], [int(r["collisions"]) for r in rs])
    return {"risk_spent_mean": _r(led["expected_mean"], 5),
            "ledger": {**led, "expected_mean": _r(led["expected_mean"], 5), "counted_mean": _r(led["counted_mean"]),
                       "counted_ci95": [_r(v) for v in led["counted_ci95"]],
                       "ratio": None if led["ratio"] is None else _r(led["ratio"], 3)}}


def place_kind(place: str) -> str:
    return re.sub(r" \d+$", "", place)


def by_cause(rs: list[dict[str, Any]], kind: Callable[[dict[str, Any]], str], kinds: tuple[str, ...]
             ) -> list[dict[str, Any]]:
    """Collision steps per flight by a cause's kind (its obstacle's motion, its place), over
    every flight of the row (a flight without a cause of the kind counts 0)."""
    per: dict[str, list[int]] = {}
    deep: dict[str, float] = {}
    for i, r in enumerate(rs):
        for c in r.get("causes", []):
            k = kind(c)
            per.setdefault(k, [0] * len(rs))[i] += int(c["steps"])
            deep[k] = max(deep.get(k, 0.0), float(c["max_depth_m"]))
    out = []
    for k in (*kinds, *sorted(set(per) - set(kinds))):
        counts = per.get(k, [0] * len(rs))
        lo, hi = stats.counts_ci(counts)
        out.append({"kind": k, "steps": int(sum(counts)), "flights": int(sum(c > 0 for c in counts)),
                    "per_flight": _r(np.mean(counts)), "per_flight_ci95": [_r(lo), _r(hi)],
                    "deepest_m": _r(deep.get(k, 0.0), 3)})
    return out


def cusps(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The distribution of reversals minus obstacles passed over the row's flights."""
    cs = [r["cusps"] for r in rs if "cusps" in r]
    if not cs:
        return {}
    ex = np.array([c["excess"] for c in cs])
    ok = int(np.sum(ex <= 0))
    return {"flights": len(cs), "excess_hist": {"<=0": ok, "1": int(np.sum(ex == 1)), "2": int(np.sum(ex == 2)),
                                                ">=3": int(np.sum(ex >= 3))},
            "no_cusp_rate": _r(ok / len(cs)), "no_cusp_ci95": [_r(v) for v in stats.clopper_pearson(ok, len(cs))],
            "excess_max": int(ex.max()), "reversals_mean": _r(np.mean([c["reversals"] for c in cs]), 2),
            "passed_mean": _r(np.mean([c["passed"] for c in cs]), 2)}


def missed(rs: list[dict[str, Any]]) -> dict[str, Any]:
    """The flights that missed the goal, with how they ended; the goal rate where it was clear."""
    miss = [{"world": r["label"].get("world", r["world"]), "seed": r["seed"], **r.get("end", {}),
             "goal_clear_at_end": r.get("goal_clear_at_end")} for r in rs if not finished(r)]
    clear = [r for r in rs if r.get("goal_clear_at_end", True)]
    hit = sum(finished(r) for r in clear)
    return {"missed_goals": sorted(miss, key=lambda m: (str(m["world"]), m["seed"])),
            "goal_rate_clear": _r(hit / len(clear)) if clear else None,
            "goal_clear_ci95": [_r(v) for v in stats.clopper_pearson(hit, len(clear))] if clear else None}


def summarize(exp: Experiment, results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One object per row: its label, the flights, the figures with intervals."""
    rows = []
    paper = dict(exp.paper)
    for label, settings in groups(exp):
        keys = [s.key for s in settings]
        rs = sorted((r for r in results if r["key"] in keys), key=lambda r: (keys.index(r["key"]), r["seed"]))
        if not rs:
            continue
        row: dict[str, Any] = {**label, **({"settings": len(settings)} if exp.rows else {}), **figures(rs),
                               **validity(rs)}
        flight_keys = {s.key for s in settings if s.controller.risk.mode == "flight"}
        if flight_keys:
            row.update(ledger([r for r in rs if r["key"] in flight_keys]))
        if exp.detail:
            row.update(time_ratio(rs, settings))
            row["depth_max_m"] = _r(max(float(r.get("depth_max_m", 0.0)) for r in rs), 3)
            row["by_motion"] = by_cause(rs, lambda c: str(c["motion"]), MOTIONS)
            row["by_place"] = by_cause(rs, lambda c: place_kind(str(c["place"])), PLACES)
            row["cusps"] = cusps(rs)
            row.update(missed(rs))
        if len(settings) == 1 and settings[0].variant in paper:
            row["paper"] = paper[settings[0].variant]
        rows.append(row)
    return rows


# --- text --------------------------------------------------------------------------------------
def label_keys(exp: Experiment) -> list[str]:
    if exp.rows is not None:
        return list(exp.rows)
    return list(dict.fromkeys(k for s in exp.settings for k, _ in s.label))


def md_table(cols: list[str], lines: list[list[str]]) -> str:
    return "\n".join(["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
                     + ["| " + " | ".join(cells) + " |" for cells in lines])


def ci_text(mean: float, ci: list[float]) -> str:
    return f"{mean:.3g} [{ci[0]:.3g}, {ci[1]:.3g}]"


def main_table(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    keys = label_keys(exp)
    cols = keys + ["flights" if exp.rows else "seeds", "collisions/flight [95 %]", "collision-free", "goal",
                   "time to goal s", "min clearance m (worst / median)", "max speed m/s (worst / median)"]
    extra = [("violation of tight rows [95 %]", lambda r: f"{r['violation_rate']:.3f} [{r['violation_ci95'][0]:.3f}, "
              f"{r['violation_ci95'][1]:.3f}]" if "violation_rate" in r else "-", "violation_rate"),
             ("worst flight steps / deepest m", lambda r: f"{r['worst_flight_collisions']} / {r['depth_max_m']:.2f}"
              if "depth_max_m" in r else "-", "depth_max_m"),
             ("time / nominal (median / p90)", lambda r: f"{r['time_ratio_median']:.2f} / {r['time_ratio_p90']:.2f}"
              if "time_ratio_median" in r else "-", "time_ratio_median"),
             ("time / shortest way (median / p90)", lambda r: f"{r['time_way_median']:.2f} / {r['time_way_p90']:.2f}"
              if "time_way_median" in r else "-", "time_way_median"),
             ("shortest way / nominal (median)", lambda r: f"{r['way_nominal_median']:.2f}"
              if "way_nominal_median" in r else "-", "way_nominal_median"),
             ("ledger/flight", lambda r: f"{r['risk_spent_mean']:.3g}" if "risk_spent_mean" in r else "-",
              "risk_spent_mean"),
             ("paper", lambda r: r.get("paper", ""), "paper")]
    used = [(c, f) for c, f, k in extra if any(k in r for r in rows)]
    lines = []
    for r in rows:
        lines.append([str(r.get(k, "-")) for k in keys] + [
            str(r["seeds"]), ci_text(r["collisions_mean"], r["collisions_ci95"]),
            share(r['collision_free_rate']), share(r['goal_rate']),
            "-" if r["time_to_goal_s"] is None else f"{r['time_to_goal_s']:.1f}",
            f"{r['min_clearance_m']:.2f} / {r['min_clearance_median_m']:.2f}",
            f"{r['max_speed_m_s']:.2f} / {r['max_speed_median_m_s']:.2f}"] + [f(r) for _, f in used])
    return md_table(cols + [c for c, _ in used], lines)


def _name(exp: Experiment, r: dict[str, Any]) -> str:
    return ", ".join(str(r[k]) for k in label_keys(exp) if r.get(k) is not None)


def detail_tables(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    """By cause (motion, place), the missed goals and the path's cusps."""
    out = []
    for title, key in (("by the obstacle's motion", "by_motion"), ("by the place on the mission", "by_place")):
        lines = [[_name(exp, r), c["kind"], str(c["steps"]), str(c["flights"]), ci_text(c["per_flight"],
                  c["per_flight_ci95"]), f"{c['deepest_m']:.2f}"] for r in rows for c in r[key]]
        out.append(f"Collision steps {title} (a step inside two obstacles counts for each):\n\n" + md_table(
            ["row", "cause", "steps", "flights with it", "steps/flight [95 %]", "deepest m"], lines))
    lines = []
    for r in rows:
        for m in r["missed_goals"][:LISTED]:
            lines.append([_name(exp, r), str(m["world"]), str(m["seed"]), str(m.get("reason", "-")),
                          f"{m.get('goal_distance_m', float('nan')):.1f}", str(m.get("place", "-")),
                          {True: "yes", False: "no", None: "-"}[m["goal_clear_at_end"]]])
        if len(r["missed_goals"]) > LISTED:
            lines.append([_name(exp, r), f"... {len(r['missed_goals']) - LISTED} more", "", "", "", "", ""])
    goal_clear = "; ".join(
        f"{_name(exp, r)}: {ci_text(100 * r['goal_rate_clear'], [100 * v for v in r['goal_clear_ci95']])} %"
        for r in rows if r.get("goal_rate_clear") is not None)
    n_missed = sum(len(r["missed_goals"]) for r in rows)
    out.append(f"Goals missed: {n_missed}; the goal reached where it was clear at the end: {goal_clear}"
               + ("\n\n" + md_table(["row", "world", "seed", "end", "distance to goal m", "where", "goal clear"], lines)
                  if lines else ""))
    lines = [[_name(exp, r), str(c["flights"]), *(str(c["excess_hist"][b]) for b in ("<=0", "1", "2", ">=3")),
              ci_text(100 * c["no_cusp_rate"], [100 * v for v in c["no_cusp_ci95"]]) + " %", str(c["excess_max"]),
              f"{c['reversals_mean']:.2f} / {c['passed_mean']:.2f}"] for r in rows if (c := r["cusps"])]
    out.append("The path's cusps: per flight, the cross-track direction's reversals minus the obstacles passed "
               "(tools.scoring.cross_track_cusps; <= 0 is the goal):\n\n"
               + md_table(["row", "flights", "<= 0", "1", "2", ">= 3", "no cusp [95 %]", "worst", "reversals / passed"],
                        lines))
    return "\n\n".join(out)


def ledger_table(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    lines = [[_name(exp, r), str(g["flights"]), f"{g['expected_mean']:.3g}",
              ci_text(g["counted_mean"], g["counted_ci95"]),
              "-" if g["ratio"] is None else f"{g['ratio']:.2f}", g["verdict"]] for r in rows if (g := r.get("ledger"))]
    return ("The ledger: the controller's own expected collision steps per flight (risk = flight) against the "
            "counted ones (`under`: it counted more than it expected):\n\n"
            + md_table(["row", "flights", "expected/flight", "counted/flight [95 %]", "counted/expected", "ledger"],
                     lines))


def markdown(exp: Experiment, rows: list[dict[str, Any]]) -> str:
    parts = [main_table(exp, rows)]
    if exp.detail and rows:
        parts.append(detail_tables(exp, rows))
    if any("ledger" in r for r in rows):
        parts.append(ledger_table(exp, rows))
    return "\n\n".join(parts)


def line(exp: Experiment, r: dict[str, Any]) -> str:
    lo, hi = r["collisions_ci95"]
    return (f"{_name(exp, r)}: {r['seeds']} flights, collisions/flight {r['collisions_mean']:.3g} "
            f"[{lo:.3g}, {hi:.3g}], "
            f"collision-free {share(r['collision_free_rate'])}, goal {share(r['goal_rate'])}, "
            f"time to goal {r['time_to_goal_s']} s, min clearance {r['min_clearance_m']} m"
            + (f", violation {r['violation_rate']:.3f} {r['violation_ci95']}" if "violation_rate" in r else "")
            + (f", ledger {r['ledger']['expected_mean']:.3g} ({r['ledger']['verdict']})" if "ledger" in r else "")
            + (f", cusp-free {100 * r['cusps']['no_cusp_rate']:.0f} %" if r.get("cusps") else ""))


# --- charts ------------------------------------------------------------------------------------
def plot(exp: Experiment, rows: list[dict[str, Any]], path: Path) -> None:
    """The experiment's chart: the risk-time chart for the risk experiments (collision steps
    per flight against time to goal, uniform deltas as a curve, budgets as points); for the
    random worlds collision steps per flight by motion and the cusps' distribution; else
    collision steps per flight per row with their intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if exp.detail:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
        _motion_bars(axes[0], exp, rows)
        _cusp_bars(axes[1], exp, rows)
    else:
        fig, ax = plt.subplots(figsize=(7.5, 4.2))
        if exp.name.startswith("risk"):
            _risk_time(ax, exp, rows)
        else:
            _bars(ax, exp, rows)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _risk_time(ax: Any, exp: Experiment, rows: list[dict[str, Any]]) -> None:
    floor = 1e-3
    names = {"stage": "uniform delta (per stage)", "obstacle": "budget per obstacle", "flight": "budget per flight"}
    for kind, style in (("stage", "o-"), ("obstacle", "s"), ("flight", "D")):
        rs = sorted((r for r in rows if r.get("risk") == kind and r["time_to_goal_s"] is not None),
                    key=lambda r: r["time_to_goal_s"])
        if not rs:
            continue
        x = [r["time_to_goal_s"] for r in rs]
        y = [max(r["collisions_mean"], floor) for r in rs]
        err = [[max(y_ - max(r["collisions_ci95"][0], floor), 0) for y_, r in zip(y, rs, strict=True)],
               [max(r["collisions_ci95"][1] - y_, 0) for y_, r in zip(y, rs, strict=True)]]
        ax.errorbar(x, y, yerr=err, fmt=style, capsize=3, label=names[kind])
        for xi, yi, r in zip(x, y, rs, strict=True):
            ax.annotate(f"{r.get('value', r['variant'])}", (xi, yi), textcoords="offset points", xytext=(5, 4),
                        fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("time to goal [s] (mean over seeds)")
    ax.set_ylabel("collision steps per flight (95 % interval)")
    ax.set_title(f"{exp.name}: risk against time (points at {floor:g} had none)", fontsize=10)
    ax.legend(fontsize=8)


def _bars(ax: Any, exp: Experiment, rows: list[dict[str, Any]]) -> None:
    y = [r["collisions_mean"] for r in rows]
    err = [[y_ - r["collisions_ci95"][0] for y_, r in zip(y, rows, strict=True)],
           [r["collisions_ci95"][1] - y_ for y_, r in zip(y, rows, strict=True)]]
    ax.bar(range(len(rows)), y, yerr=err, capsize=3, color="tab:blue", alpha=0.8)
    ax.set_xticks(range(len(rows)), [_name(exp, r) for r in rows], rotation=20, fontsize=8, ha="right")
    ax.set_ylabel("collision steps per flight (95 % interval)")
    ax.set_title(f"{exp.name} ({rows[0]['seeds'] if rows else 0} seeds per setting)", fontsize=10)
    for i, r in enumerate(rows):
        ax.annotate(f"goal {100 * r['goal_rate']:.0f} %", (i, y[i]), textcoords="offset points", xytext=(0, 3),
                    ha="center", fontsize=7)


def _motion_bars(ax: Any, exp: Experiment, rows: list[dict[str, Any]]) -> None:
    width = 0.8 / max(len(rows), 1)
    for j, r in enumerate(rows):
        cs = r["by_motion"]
        y = [c["per_flight"] for c in cs]
        err = [[c["per_flight"] - c["per_flight_ci95"][0] for c in cs], [c["per_flight_ci95"][1] - c["per_flight"]
                                                                         for c in cs]]
        ax.bar(np.arange(len(cs)) + j * width, y, width, yerr=err, capsize=2, label=_name(exp, r))
    if rows:
        ax.set_xticks(np.arange(len(rows[0]["by_motion"])) + 0.4 - width / 2,
                      [c["kind"] for c in rows[0]["by_motion"]], fontsize=8)
    ax.set_ylabel("collision steps per flight (95 % interval)")
    ax.set_title(f"{exp.name}: collisions by the obstacle's motion", fontsize=10)
    ax.legend(fontsize=8)


def _cusp_bars(ax: Any, exp: Experiment, rows: list[dict[str, Any]]) -> None:
    bins = ("<=0", "1", "2", ">=3")
    width = 0.8 / max(len(rows), 1)
    for j, r in enumerate(rows):
        c = r.get("cusps") or {}
        n = max(c.get("flights", 0), 1)
        ax.bar(np.arange(4) + j * width, [100 * c.get("excess_hist", {}).get(b, 0) / n for b in bins], width,
               label=_name(exp, r))
    ax.set_xticks(np.arange(4) + 0.4 - width / 2, [f"excess {b}" for b in bins], fontsize=8)
    ax.set_ylabel("flights [%]")
    ax.set_title("the path's cusps: reversals minus obstacles passed", fontsize=10)
    ax.legend(fontsize=8)
