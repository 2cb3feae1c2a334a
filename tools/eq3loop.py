"""The controller's closed-loop test bench: the paper's nonlinear model (eq. 3, RK4) with a
simple PD attitude loop, the scenario's gaussian obstacles (true positions redrawn around
known means, the paper's Fig. 3). Fast and simple: the tests and the solver benchmark use
it; `tools.sim` flies the mock vehicle's full plant and autopilot instead, and
`tools.closed_loop_demo` draws a flight of this one."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from smpc_offboard.contracts.scenario import Scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.controller import Diagnostics, SmpcController
from smpc_offboard.core.frames import euler_zxy_from_matrix, rotation_zxy
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.model import QuadParams, dynamics_eq3
from tools.scoring import score_tracks

F64 = NDArray[np.float64]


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
    diag: list[Diagnostics] = field(default_factory=list)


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
    t_arr = np.asarray(ts)
    truth = {oid: (t_arr, otrue[:, j], float(radii[j])) for j, (oid, *_r) in enumerate(obs)} if schedule is None else {}
    s = score_tracks(t_arr, pos, np.ones(len(t_arr), dtype=bool), truth, mission.goal_enu_m,
                     sc.mission.goal_tolerance_m)
    coll, minc = s.collisions, s.min_clearance_m
    return SimResult(np.asarray(ts), pos, otrue, radii, np.asarray(solve), sts,
                     not np.isnan(goal_time), float(goal_time), coll, minc, fallbacks, diags)
