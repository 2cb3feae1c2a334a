"""SmpcController: the paper's stochastic MPC, one control step at a time.

`step(t, state, predictions)` re-solves the chance-constrained QP from the latest state and
returns the first input as an attitude + thrust setpoint, the predicted plan and
diagnostics. No I/O, no clock: t is passed in; the solve time is the solver's own figure.

It wires the parts, each with one job and its own state:
- `reference.MissionReference` and `IntegralAction`: the varying set point over the horizon
  (progress, yaw, cross-track clamp) and eq. (8)'s integrators;
- `rows.ObstacleRows`: which obstacles, their half-spaces and spreads (eq. 4-6);
- `risk`: each obstacle's delta (per stage, per obstacle or per flight) and the ledger;
- the QP (core.qp): eq. (10) with the rows, set up once and updated each step;
- `shaping.CommandShaper`: hard limits, tilt, rates, thrust cap, eq. (1)'s thrust;
- `fallback`: the shifted plan, then a braking hover, when the QP fails.
The controller's own state between steps is `StepMemory`; what one step computes on its way
(the motion, the rows) is passed from part to part, never kept.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core import chance, frames
from smpc_offboard.core.control import guide, rows_kernel
from smpc_offboard.core.control.config import ControllerConfig, resolve_solver
from smpc_offboard.core.control.fallback import fallback_command, hover_plan
from smpc_offboard.core.control.guide import GuidePath, GuideRequest
from smpc_offboard.core.control.reference import (
    IntegralAction,
    MissionReference,
    StageReference,
    clamp,
    near_speed_scale,
)
from smpc_offboard.core.control.results import Diagnostics, ObstacleRows, Plan, StepResult
from smpc_offboard.core.control.risk import RiskLedger, make_allocator
from smpc_offboard.core.control.rows import ObstacleRows as RowBuilder
from smpc_offboard.core.control.rows import RowGeometry, linearization_points
from smpc_offboard.core.control.shaping import CommandShaper, TickMotion
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.model import PredictionModel
from smpc_offboard.core.qp import (
    ClarabelBackend,
    DaqpBackend,
    DenseBackend,
    OsqpBackend,
    QpSolution,
    SmpcProblem,
    SparseBackend,
    make_qp,
)

F64 = NDArray[np.float64]


def make_backend(cfg: ControllerConfig) -> SparseBackend | DenseBackend:
    solver = resolve_solver(cfg)
    if solver == "clarabel":
        return ClarabelBackend()
    if solver == "daqp":
        return DaqpBackend()
    return OsqpBackend(eps_abs=cfg.solver_eps, eps_rel=cfg.solver_eps)


@dataclass
class StepMemory:
    """The controller's own state between steps (its parts keep theirs)."""

    t: float | None = None
    plan: Plan | None = None     # the last solved plan: warm start, linearization, fallback
    failures: int = 0            # consecutive QP failures
    held: bool = False           # the plan was held off the reference by an obstacle: integrators frozen


@dataclass(frozen=True)
class StepRows:
    """The obstacle rows of this step (K considered)."""

    geo: RowGeometry
    b_rel: F64     # (K, N) offsets in the QP's frame
    b_world: F64   # (K, N)
    base: F64      # (K, N) a' mu + r_obs, the collision boundary


class SmpcController:
    """The stochastic MPC of the paper (sections II-V), step by step."""

    def __init__(self, config: ControllerConfig, mission: Mission,
                 backend: SparseBackend | DenseBackend | None = None) -> None:
        cfg = self.cfg = config
        self.mission = mission
        chance.back_off_factor(cfg.risk.delta)  # a delta outside (0, 0.5] fails here, not in flight
        self.model = PredictionModel(cfg.model, cfg.params, cfg.roll_time_constant_s, cfg.pitch_time_constant_s)
        self.problem = SmpcProblem(self.model, cfg.horizon, cfg.mpc_dt_s, cfg.max_obstacles, cfg.weights,
                                   cfg.bounds, cfg.input_blocks, cfg.hover_thrust_normalized)
        self._backend = backend or make_backend(cfg)
        self.qp = make_qp(self.problem, self._backend)
        self.stage_t_s: F64 = cfg.mpc_dt_s * np.arange(cfg.horizon + 1, dtype=np.float64)
        self._near_stages = max(1, int(round(1.0 / cfg.mpc_dt_s)))   # the next second: integrators' hold
        vb, tilt, lay = cfg.bounds.max_vel_m_s, cfg.bounds.max_tilt_rad, self.problem.layout
        hi = lay.soft_columns(position=cfg.bounds_max_enu_m, velocity=(vb[0], vb[0], vb[1]), tilt=tilt)
        lo = lay.soft_columns(position=cfg.bounds_min_enu_m, velocity=(-vb[0], -vb[0], -vb[1]), tilt=-tilt)
        self._soft_lo, self._soft_hi = np.tile(lo, (cfg.horizon, 1)), np.tile(hi, (cfg.horizon, 1))
        self._soft_pos = lay.soft_column_of(lay.states.pos)
        self._new_parts()

    def _new_parts(self) -> None:
        cfg = self.cfg
        self.memory = StepMemory()
        self.reference = MissionReference(cfg.reference, self.mission, self.stage_t_s)
        self.integral = IntegralAction(cfg.reference)
        self.rows = RowBuilder(cfg.obstacles, cfg.max_obstacles, cfg.horizon)
        n0 = cfg.risk.initial_boundary_s / cfg.mpc_dt_s if cfg.risk.mode == "obstacle" else 0.0
        self.ledger = RiskLedger(initial_boundary_steps=n0)
        self.risk = make_allocator(cfg.risk, cfg.obstacles.r_safe_m, cfg.mpc_dt_s, self.mission, self.ledger)
        self.shaper = CommandShaper(cfg)

    def guide_request(self, t: float, state: VehicleState,
                      predictions: Sequence[ObstaclePrediction]) -> GuideRequest | None:
        """What the guide planner needs now (guide.plan, run outside the tick), or None while it
        has nothing to plan: guides off, or before the take-off is over."""
        g, progress = self.cfg.guide, self.reference.progress_s
        if not g.enabled or progress is None or progress < self.mission.takeoff_end_s - 1e-6:
            return None
        risk = self.cfg.risk
        gap = (risk.gap_width_m, min(risk.delta, risk.gap_delta_max)) if risk.mode == "flight" else (0.0, 0.0)
        # other vehicles move on plans of their own: the MPC's rows keep clear of them, the guide does not route
        fixed = [p for p in predictions if p.source != "vehicle"]
        obstacles = guide.inflated_obstacles(g, fixed, self.cfg.obstacles.r_safe_m, self.cfg.mpc_dt_s, *gap,
                                             from_xy=np.asarray(state.pos_enu_m)[:2],
                                             speed_m_s=self.mission.spec.speed_m_s)
        return GuideRequest(t, np.array(state.pos_enu_m, dtype=float), progress, obstacles)

    def plan_guide(self, request: GuideRequest, previous: GuidePath | None = None) -> GuidePath:
        """guide.plan for this controller's mission (pure; the caller decides on which thread)."""
        return guide.plan(self.cfg.guide, self.mission, request, previous)

    def follow_guide(self, path: GuidePath | None) -> None:
        """The reference follows this guide from the next step (None: the mission's own path)."""
        self.reference.follow(path)

    def reset(self) -> None:
        """A controller that flies like a new one: every part's state and the QP's warm start."""
        self._new_parts()
        self.qp = make_qp(self.problem, self._backend)

    @property
    def stage_offsets_s(self) -> F64:
        """Times ahead of now of stages k = 1..N, for the tracker's predictions."""
        return self.stage_t_s[1:].copy()

    # ------------------------------------------------------------------------------------
    def step(self, t: float, state: VehicleState, predictions: Sequence[ObstaclePrediction] = (),
             speed_scale: float = 1.0) -> StepResult:
        """One control step. speed_scale in [0, 1] slows the mission's clock (0: stop where
        the reference is), for a silent obstacle feed."""
        cfg, mem = self.cfg, self.memory
        scale = clamp(float(speed_scale), 0.0, 1.0)
        dt_tick = 0.0 if mem.t is None else clamp(t - mem.t, 0.0, 1.0)
        mem.t = t
        p0, vel = np.asarray(state.pos_enu_m, float), np.asarray(state.vel_enu_m_s, float)
        g = self.reference.guide
        if g is None or not (g.blocked or g.covered):  # on the way (a wait point is no place to slow)
            rc, r_safe = cfg.reference, cfg.obstacles.r_safe_m
            fixed = [p for p in predictions if p.source != "vehicle"]
            others = [p for p in predictions if p.source == "vehicle"]
            scale *= min(near_speed_scale(rc.slow_within_s, rc.slow_floor, p0, vel, fixed, r_safe),
                         near_speed_scale(rc.vehicle_slow_within_s, rc.vehicle_slow_floor, p0, vel, others, r_safe))
        ref = self.reference.step(p0, dt_tick, scale)
        yaw = ref.yaw_enu_rad
        self.qp.set_yaw(yaw)
        phi, theta, psi_meas = frames.euler_zxy_from_quat(state.q_enu_flu)
        airborne = state.armed and state.landed is not True
        frozen = self.integral.update(p0 - ref.pos_enu_m[0], dt_tick, airborne, mem.held)
        x0 = self.model.state_from(np.zeros(3), vel, phi, theta, frames.wrap_pi(psi_meas - yaw),
                                   np.asarray(state.rates_flu_rad_s))
        self.qp.set_initial(np.concatenate([x0, self.integral.integral]))
        first = self.shaper.last is None
        u_prev = self.shaper.begin(phi, theta)  # the first input changes from it at most at its rate
        motion = TickMotion(p0, vel, cfg.mpc_dt_s if first else dt_tick)
        if cfg.model == "attitude":
            self.qp.set_previous_input(u_prev, motion.dt_s)
        self._set_reference(ref, p0)
        rows = self._set_obstacles(t, p0, vel, ref, predictions)
        sol = self.qp.solve()
        if cfg.obstacles.linearization == "converged" and rows is not None:
            rows, sol = self._converge(t, p0, vel, ref, predictions, rows, sol)
        if sol.ok and sol.x is not None:
            return self._accept(t, p0, ref, frozen, rows, sol, motion)
        return self._fallback(t, p0, vel, ref, frozen, rows, sol, motion)

    def _set_reference(self, ref: StageReference, p0: F64) -> None:
        """The references, the integrators' affine term and the soft bounds, in the QP's frame."""
        cfg, n, lay = self.cfg, self.cfg.horizon, self.problem.layout
        att_ref, u_ref = self.model.reference(ref.acc_enu_m_s2, ref.vel_enu_m_s, ref.yaw_enu_rad)
        sts = lay.states
        z_ref = np.zeros((n + 1, lay.nz))
        z_ref[:, sts.pos], z_ref[:, sts.vel], z_ref[:, sts.tilt] = ref.pos_rel_m, ref.vel_enu_m_s, att_ref
        self.qp.set_reference(z_ref, u_ref[:n])
        c = np.zeros((n, lay.nz))
        c[:, lay.integral] = -self.problem.dt_s * ref.pos_rel_m[:n]   # i_{k+1} = i_k + dt (p_k - r_k)
        self.qp.set_affine(c)
        # soft bounds: the environment box, the altitude floor (below the reference), speed, tilt
        lo, hi, pc = self._soft_lo.copy(), self._soft_hi.copy(), self._soft_pos
        lo[:, pc] -= p0
        hi[:, pc] -= p0
        up = pc.start + 2
        floor = np.minimum(cfg.altitude_floor_m, ref.pos_enu_m[1:, 2] - 0.5)
        lo[:, up] = np.maximum(lo[:, up], floor - p0[2])
        self.qp.set_soft_bounds(lo, hi)

    def _set_obstacles(self, t: float, p0: F64, vel: F64, ref: StageReference,
                       predictions: Sequence[ObstaclePrediction], lin: F64 | None = None) -> StepRows | None:
        cfg, n, m = self.cfg, self.cfg.horizon, self.cfg.max_obstacles
        a_all, b_all, active = np.zeros((m, n, 2)), np.zeros((m, n)), np.zeros(m, dtype=bool)
        if m == 0 or not predictions:
            self.qp.set_obstacles(a_all, b_all, active)
            return None
        if lin is None:
            lin = linearization_points(cfg.obstacles, self.memory.plan, t, p0[:2], n)
        geo = self.rows.geometry(predictions, lin, p0[:2], ref.direction_xy)
        deltas = self.risk.deltas(geo, ref.progress_s)
        b_rel, b_world, base = self.rows.offsets(geo, deltas, p0[:2], vel[:2], self.stage_t_s[1:])
        k = len(geo.ids)
        a_all[:k], b_all[:k], active[:k] = geo.normals, b_rel, True
        self.qp.set_obstacles(a_all, b_all, active, geo.ids)
        return StepRows(geo, b_rel, b_world, base)

    def _converge(self, t: float, p0: F64, vel: F64, ref: StageReference, predictions: Sequence[ObstaclePrediction],
                  rows: StepRows, sol: QpSolution) -> tuple[StepRows, QpSolution]:
        """Sequential convex programming: the half-spaces re-linearized at the plan just found
        until it moves less than scp_tolerance_m (or scp_max_iterations); a failed re-solve
        keeps the last good plan."""
        cfg, pos = self.cfg.obstacles, self.model.states.pos
        for _ in range(cfg.scp_max_iterations):
            if not sol.ok or sol.x is None:
                break
            lin = self.qp.states(sol.x)[1:, pos][:, :2] + p0[:2]
            rows2 = self._set_obstacles(t, p0, vel, ref, predictions, lin=lin)
            sol2 = self.qp.solve()
            if rows2 is None or not sol2.ok or sol2.x is None:
                break
            moved = float(np.max(np.abs(self.qp.states(sol2.x)[1:, pos][:, :2] + p0[:2] - lin)))
            rows, sol = rows2, sol2
            if moved < cfg.scp_tolerance_m:
                break
        return rows, sol

    # ------------------------------------------------------------------------------------
    def _first_command(self, zs: F64, us: F64, yaw: float) -> tuple[F64, float]:
        """The plan's first command and the yaw to send it at."""
        cfg, sts = self.cfg, self.model.states
        if cfg.model == "attitude":
            return np.array(us[0, :3], dtype=float), yaw
        # the full model: the attitude planned one autopilot lag ahead (it needs that long to get there)
        s = float(np.clip(cfg.full_setpoint_lead_s / cfg.mpc_dt_s, 1.0, cfg.horizon))
        i0 = int(np.floor(s))
        i1, w1 = min(i0 + 1, cfg.horizon), s - i0
        att = (1 - w1) * zs[i0, sts.attitude] + w1 * zs[i1, sts.attitude]
        return np.array([att[0], att[1], us[0, 0] / cfg.params.mass_kg]), yaw + float(att[2])

    def _accept(self, t: float, p0: F64, ref: StageReference, frozen: bool, rows: StepRows | None,
                sol: QpSolution, motion: TickMotion) -> StepResult:
        assert sol.x is not None
        cfg, qp, mem, sts = self.cfg, self.qp, self.memory, self.model.states
        zs, us = qp.states(sol.x), qp.inputs(sol.x)
        cmd, sp_yaw = self._first_command(zs, us, ref.yaw_enu_rad)
        sp, why = self.shaper.setpoint(cmd, sp_yaw, motion)
        att = np.zeros((cfg.horizon + 1, 3))
        att[:, :sts.attitude.stop - sts.attitude.start] = zs[:, sts.attitude]
        plan = Plan(t, cfg.mpc_dt_s, zs[:, sts.pos] + p0, zs[:, sts.vel].copy(), us.copy(), att)
        mem.plan, mem.failures = plan, 0
        n_active, slack_max, out_rows = 0, 0.0, None
        mem.held = False
        if rows is not None:
            px, geo = sts.pos.start, rows.geo
            plan_xy = np.ascontiguousarray(zs[1:, px:px + 2])
            resid, boundary, mem.held = rows_kernel.plan_rows(geo.normals, rows.b_rel, plan_xy, self._near_stages)
            n_active = int(np.count_nonzero(boundary))
            out_rows = ObstacleRows(geo.ids, geo.normals.copy(), rows.b_world, np.abs(resid) < 1e-3, resid < -1e-3)
            next_xy = zs[1, px:px + 2] + p0[:2]
            # the ledger: the expected collision steps of this tick (the plan's next stage), per MPC step
            self.ledger.record(geo.ids, boundary, geo.normals[:, 0] @ next_xy - rows.base[:, 0], geo.sigma[:, 0],
                               motion.dt_s / cfg.mpc_dt_s)
            slack_max = max(float(qp.obstacle_slacks(sol.x)[:len(geo.ids)].max()), 0.0)
        diag = self._diagnostics(sol, ref, frozen, rows, "none", why, obstacle_rows_active=n_active,
                                 obstacle_slack_max=slack_max,
                                 soft_slack_max=max(float(qp.soft_slacks(sol.x).max()), 0.0))
        return StepResult(sp, plan, diag, out_rows)

    def _fallback(self, t: float, p0: F64, vel: F64, ref: StageReference, frozen: bool, rows: StepRows | None,
                  sol: QpSolution, motion: TickMotion) -> StepResult:
        """Solver failure: the previous plan shifted, then a braking hover. Never NaN."""
        cfg, mem = self.cfg, self.memory
        mem.failures += 1
        which, cmd, sp_yaw = fallback_command(cfg, mem.plan, mem.failures, t, vel, ref.yaw_enu_rad)
        sp, why = self.shaper.setpoint(cmd, sp_yaw, motion)
        plan = mem.plan if which == "shifted" and mem.plan is not None else hover_plan(
            t, p0, cfg.horizon, cfg.mpc_dt_s, self.model.nu)
        diag = self._diagnostics(sol, ref, frozen, rows, which, why, obstacle_rows_active=0,
                                 obstacle_slack_max=np.nan, soft_slack_max=np.nan)
        return StepResult(sp, plan, diag)

    def _diagnostics(self, sol: QpSolution, ref: StageReference, frozen: bool, rows: StepRows | None,
                     fallback: str, hard_limit: str, **figures: float) -> Diagnostics:
        return Diagnostics(status=sol.status, ok=fallback == "none", iterations=sol.iterations,
                           solve_time_s=sol.solve_time_s, fallback=fallback,  # type: ignore[arg-type]
                           failures=self.memory.failures,
                           obstacles_considered=0 if rows is None else len(rows.geo.ids),
                           progress_s=ref.progress_s, yaw_enu_rad=ref.yaw_enu_rad,
                           integral=self.integral.integral.copy(), integral_frozen=frozen,
                           reference_enu_m=ref.pos_enu_m[0].copy(),
                           obstacle_ids=() if rows is None else rows.geo.ids, hard_limit=hard_limit,
                           risk_spent=self.ledger.spent, step_risk=self.risk.step_risk,
                           guide=self.reference.guide_state,
                           obstacle_rows_active=int(figures["obstacle_rows_active"]),
                           obstacle_slack_max=figures["obstacle_slack_max"],
                           soft_slack_max=figures["soft_slack_max"])
