"""A flight of the controller on the eq. (3) test bench (tools.eq3loop), drawn.

`python -m tools.closed_loop_demo [--scenario F] [--seconds S] [--seed N] [--model full] [--out PNG]`
flies SmpcController through a scenario's gaussian obstacles and writes a PNG of the path.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from smpc_offboard.app.config import controller_for_scenario
from smpc_offboard.contracts.scenario import Scenario, load_scenario
from tools.eq3loop import SimResult, run


def plot(sc: Scenario, res: SimResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Ellipse

    fig, ax = plt.subplots(figsize=(10, 5))
    for o in sc.obstacles:
        ax.add_patch(Circle(o.center_enu_m, o.radius_m, color="tab:red", alpha=0.3))
        w, v = np.linalg.eigh(np.asarray(o.covariance_m2))
        ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
        ax.add_patch(Ellipse(o.center_enu_m, 2 * (o.radius_m + 2 * np.sqrt(w[1])),
                             2 * (o.radius_m + 2 * np.sqrt(w[0])), angle=ang, fill=False,
                             ls="--", color="tab:red"))
        ax.annotate(o.id, o.center_enu_m, ha="center", va="center")
    wp = np.asarray(sc.mission.waypoints_enu_m) if sc.mission.waypoints_enu_m else None
    if wp is not None:
        ax.plot(wp[:, 0], wp[:, 1], "k--", lw=0.8, label="reference")
    ax.plot(res.pos[:, 0], res.pos[:, 1], "tab:blue", label="SMPC path")
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(f"{sc.name}: collisions {res.collisions}, min clearance {res.min_clearance_m:.2f} m")
    ax.legend(loc="upper right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/env1.toml")
    ap.add_argument("--seconds", type=float, default=50.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--model", choices=["attitude", "full"], default="attitude")
    ap.add_argument("--delta", type=float, default=0.05)
    ap.add_argument("--out", default="runs/closed_loop_demo.png")
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    cfg = controller_for_scenario(sc, {"model": a.model, "risk.delta": a.delta})
    res = run(sc, cfg, a.seconds, a.seed)
    plot(sc, res, Path(a.out))
    summary = {
        "scenario": sc.name, "goal_reached": res.goal_reached, "goal_time_s": res.goal_time_s,
        "collisions": res.collisions, "min_clearance_m": round(res.min_clearance_m, 3),
        "solve_ms_p50": round(float(np.median(res.solve_ms)), 3),
        "solve_ms_p99": round(float(np.percentile(res.solve_ms, 99)), 3),
        "fallbacks": res.fallbacks, "plot": a.out,
    }
    if a.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"{k:>16}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
