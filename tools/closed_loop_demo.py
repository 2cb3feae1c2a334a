"""In-process closed loop on the paper's nonlinear model (eq. 3) with a simple attitude loop.

`python -m tools.closed_loop_demo [--scenario F] [--seconds S] [--seed N] [--out PNG]` flies
SmpcController through a scenario's gaussian obstacles (true positions redrawn around known
means, the paper's Fig. 3) and writes a PNG of the path and the obstacles. The functions
here are also the controller's closed-loop test bench.
"""

from __future__ import annotations

import os

# The QPs' matrices are small: one BLAS thread is faster at the tail and far more
# deterministic for a control loop than threads contending for two cores (tools.bench_solver).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from smpc_offboard import frames
from smpc_offboard.controller import ControllerConfig, SmpcController
from smpc_offboard.missions import Mission
from smpc_offboard.model import QuadParams, dynamics_eq3, euler_zxy_from_matrix, rotation_zxy
from smpc_offboard.scenario import Scenario, load_scenario
from smpc_offboard.types import ObstaclePrediction, VehicleState

F64 = NDArray[np.float64]


def params_from_scenario(sc: Scenario, mass_scale: float = 1.0) -> QuadParams:
    v = sc.vehicle
    return QuadParams(v.mass_kg * mass_scale, v.inertia_kg_m2, v.arm_length_m, v.rotor_max_thrust_n,
                      v.drag_coefficient, v.yaw_moment_coefficient_m)


def config_for(sc: Scenario, **kw: object) -> ControllerConfig:
    e = sc.environment
    base = ControllerConfig(params=params_from_scenario(sc), bounds_min_enu_m=e.bounds_min_enu_m,
                            bounds_max_enu_m=e.bounds_max_enu_m, altitude_floor_m=e.altitude_floor_m)
    return replace(base, **kw)  # type: ignore[arg-type]


@dataclass
class Eq3Plant:
    """eq. (3) integrated by RK4, a PD attitude loop on Euler angles, ground contact."""

    params: QuadParams
    x: F64
    kp: float = 60.0
    kd: float = 12.0

    def step(self, dt: float, phi_sp: float, th_sp: float, psi_sp: float, thrust_n: float) -> None:
        ixx, iyy, izz = self.params.inertia_kg_m2
        e = np.array([phi_sp - self.x[6], th_sp - self.x[7], frames.wrap_pi(psi_sp - self.x[8])])
        mom = np.array([ixx, iyy, izz]) * (self.kp * e - self.kd * self.x[9:12])
        u = np.array([np.clip(thrust_n, 0.0, self.params.max_thrust_n), *mom])

        def f(x: F64) -> F64:
            return dynamics_eq3(x, u, self.params)

        x = self.x
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        if x[2] <= 0.0:  # ground: rests, no sinking
            x[2] = 0.0
            x[3:6] = np.where(np.arange(3) == 2, max(x[5], 0.0), 0.0)
            if thrust_n < self.params.hover_thrust_n:
                x[6:8], x[9:12] = 0.0, 0.0
        self.x = x

    def state(self, t: float) -> VehicleState:
        x = self.x
        q = frames.wxyz_from_rotation(Rotation.from_matrix(rotation_zxy(x[6], x[7], x[8])))
        # body rates p, q, r of eq. (3) are FLU body rates
        return VehicleState(t, x[0:3], x[3:6], q, x[9:12], armed=True, mode="OFFBOARD",
                            landed=bool(x[2] <= 0.01))


@dataclass
class SimResult:
    t: F64
    pos: F64
    obstacles_true: F64  # (T, n_obs, 2) at each control tick
    radii: F64
    solve_ms: F64
    statuses: list[str]
    goal_reached: bool
    goal_time_s: float
    collisions: int
    min_clearance_m: float
    fallbacks: int
    diag: list[object] = field(default_factory=list)


def run(sc: Scenario, cfg: ControllerConfig, seconds: float, seed: int = 0, *,
        plant_params: QuadParams | None = None, start_enu_m: F64 | None = None,
        predictions_fn: object = None, control_hz: float = 50.0, plant_hz: float = 250.0,
        airborne: bool = False, obstacle_override: list[tuple[str, F64, float, F64]] | None = None,
        keep_diag: bool = False,
        schedule: Callable[[float], list[tuple[str, F64, float, F64]]] | None = None) -> SimResult:
    """Fly the controller on eq. (3). Obstacles: gaussian redraws around their means
    (the controller is given the mean and the scenario covariance), or an override list
    of (id, mean, radius, cov), or a schedule giving that list (static obstacles) at time t."""
    rng = np.random.default_rng(seed)
    start = np.asarray(sc.vehicle.start_enu_m if start_enu_m is None else start_enu_m, float)
    mission = Mission(sc.mission, start)
    ctl = SmpcController(cfg, mission)
    x0 = np.zeros(12)
    x0[0:3] = start
    x0[8] = sc.vehicle.start_yaw_enu_rad
    if airborne:
        x0[8] = float(np.arctan2(*mission.direction_xy(0.0)[::-1]))
    plant = Eq3Plant(plant_params or cfg.params, x0)
    obs = obstacle_override or [(o.id, np.asarray(o.center_enu_m), o.radius_m,
                                 np.asarray(o.covariance_m2)) for o in sc.obstacles]
    redraw_hz = {o.id: o.redraw_hz for o in sc.obstacles}
    true_pos = {oid: m.copy() for oid, m, _, _ in obs}
    n_sub = max(1, int(round(plant_hz / control_hz)))
    dt_c = 1.0 / control_hz
    N = cfg.horizon
    ts, ps, ots, solve, sts, diags = [], [], [], [], [], []
    next_redraw = {oid: 0.0 for oid, *_ in obs}
    goal_time = np.nan
    fallbacks = 0
    steps = int(seconds * control_hz)
    for i in range(steps):
        t = i * dt_c
        for oid, mean, _, cov in obs if schedule is None else ():
            if t >= next_redraw[oid]:
                true_pos[oid] = rng.multivariate_normal(mean, cov) if np.any(cov) else mean.copy()
                next_redraw[oid] = t + 1.0 / redraw_hz.get(oid, 10.0)
        st = plant.state(t)
        if schedule is not None:
            obs = schedule(t)
            true_pos = {oid: m.copy() for oid, m, _, _ in obs}
        preds = [ObstaclePrediction(oid, r, np.tile(mean, (N, 1)), np.tile(cov, (N, 1, 1)))
                 for oid, mean, r, cov in obs]
        res = ctl.step(t, st, preds)
        d = res.diagnostics
        fallbacks += d.fallback != "none"
        sp = res.setpoint
        rot = frames.rotation_from_wxyz(sp.q_enu_flu)
        phi, th, psi = euler_zxy_from_matrix(rot.as_matrix())
        for _ in range(n_sub):
            plant.step(dt_c / n_sub, phi, th, psi, sp.thrust_n)
        ts.append(t)
        ps.append(plant.x[0:3].copy())
        if schedule is None:
            ots.append(np.array([true_pos[oid] for oid, *_ in obs]) if obs else np.zeros((0, 2)))
        solve.append(d.solve_time_s * 1e3)
        sts.append(d.status)
        if keep_diag:
            diags.append(d)
        if np.isnan(goal_time) and mission.at_goal(plant.x[0:3]):
            goal_time = t
    pos = np.asarray(ps)
    otrue = np.asarray(ots) if schedule is None else np.zeros((len(ps), 0, 2))
    radii = np.array([r for _, _, r, _ in obs])
    coll, minc = score_collisions(np.asarray(ts), pos, otrue, radii, control_hz)
    return SimResult(np.asarray(ts), pos, otrue, radii, np.asarray(solve), sts,
                     not np.isnan(goal_time), float(goal_time), coll, minc, fallbacks, diags)


def score_collisions(t: F64, pos: F64, obs_true: F64, radii: F64, hz: float) -> tuple[int, float]:
    """Collisions as the paper counts them: MPC steps (10 Hz) with the drone's true distance
    to an obstacle's true centre below the obstacle radius; and the minimum clearance."""
    if obs_true.shape[1] == 0:
        return 0, float("inf")
    stride = max(1, int(round(hz / 10.0)))
    d = np.linalg.norm(pos[:, None, :2] - obs_true, axis=2) - radii[None]
    steps = d[::stride]
    return int(np.sum(np.any(steps < 0.0, axis=1))), float(np.min(d))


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
    cfg = config_for(sc, model=a.model, delta=a.delta)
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
