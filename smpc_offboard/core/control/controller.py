"""SmpcController: the paper's stochastic MPC as one pure object.

`step(t, state, predictions)` re-solves the chance-constrained QP from the latest state and
returns the first input as an attitude + thrust setpoint, the predicted plan and
diagnostics. No I/O, no clock: t is passed in; the solve time is the solver's own figure.
State kept explicitly: progress along the mission, integrators, the previous plan (warm
start and re-linearization), the side chosen per obstacle, the failure count.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import ObstaclePrediction, Setpoint, VehicleState
from smpc_offboard.core import chance, frames
from smpc_offboard.core import chance_kernels as ck
from smpc_offboard.core import missions_kernels as mk
from smpc_offboard.core.control import limits
from smpc_offboard.core.control.config import ControllerConfig, resolve_solver
from smpc_offboard.core.frames import euler_zxy_from_quat, quat_zxy
from smpc_offboard.core.missions import Mission, Reference
from smpc_offboard.core.model import GRAVITY_M_S2, PredictionModel
from smpc_offboard.core.qp import (
    ClarabelBackend,
    DaqpBackend,
    DenseBackend,
    OsqpBackend,
    QpSolution,
    SmpcProblem,
    SparseBackend,
    make_qp,
    tilt_polygon_normals,
)

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Plan:
    t: float
    dt_s: float
    positions_enu_m: F64   # (N+1, 3), stage 0 = now
    velocities_enu_m_s: F64
    inputs: F64            # (N, nu)
    attitudes: F64         # (N+1, 3): roll, pitch (yaw frame) and yaw off the setpoint's yaw


@dataclass(frozen=True)
class Diagnostics:
    status: str
    ok: bool
    iterations: int
    solve_time_s: float
    fallback: Literal["none", "shifted", "brake"]
    failures: int
    obstacles_considered: int
    obstacle_rows_active: int
    obstacle_slack_max: float
    soft_slack_max: float
    progress_s: float
    yaw_enu_rad: float
    integral: F64
    integral_frozen: bool
    reference_enu_m: F64
    obstacle_ids: tuple[str, ...] = ()
    hard_limit: str = ""   # "speed" | "box" when limits.py clipped the command, else ""
    risk_spent: float = 0.0  # the ledger: the expected collision steps spent so far (risk = flight reads it)
    step_risk: float = 0.0   # risk = flight: the collision probability allocated per boundary step


@dataclass(frozen=True)
class ObstacleRows:
    """The obstacle half-spaces of a solved step, world frame: a' p_k >= b per obstacle and
    stage k = 1..N (eq. 8 tightened), and which of them the plan lies on."""

    ids: tuple[str, ...]
    normals: F64          # (n, N, 2)
    offsets_m: F64        # (n, N)
    tight: NDArray[np.bool_]  # (n, N): the plan on the boundary (within 1 mm)
    inside: NDArray[np.bool_]  # (n, N): the plan past it (the obstacle's slack took up the difference)


@dataclass(frozen=True)
class StepResult:
    setpoint: Setpoint
    plan: Plan
    diagnostics: Diagnostics
    rows: ObstacleRows | None = None


def _clamp(x: float, lo: float, hi: float) -> float:
    """np.clip for one float (a tenth of its cost); NaN goes to lo, never through."""
    return lo if not x >= lo else (hi if x > hi else x)


def make_backend(cfg: ControllerConfig) -> SparseBackend | DenseBackend:
    solver = resolve_solver(cfg)
    if solver == "clarabel":
        return ClarabelBackend()
    if solver == "daqp":
        return DaqpBackend()
    return OsqpBackend(eps_abs=cfg.solver_eps, eps_rel=cfg.solver_eps)


@dataclass
class _Memory:
    t: float | None = None
    tau: float | None = None
    yaw: float | None = None
    integral: F64 = field(default_factory=lambda: np.zeros(3))
    plan: Plan | None = None
    plan_t: float = -np.inf
    failures: int = 0
    last_good_t: float = -np.inf
    sides: dict[str, float] = field(default_factory=dict)
    held: bool = False
    command: F64 | None = None   # the last command [phi, theta, a_z] (yaw frame) after shaping
    # risk = obstacle: per obstacle considered, [boundary steps executed, boundary steps of the
    # encounter (executed + planned, never decreasing)] at the MPC step (10 Hz, the scorer's)
    encounters: dict[str, list[float]] = field(default_factory=dict)
    # risk = flight: the expected collision steps spent so far (the planned next stage's
    # collision probability of every obstacle considered, per MPC step flown), and the
    # per-step collision probability allocated at the last step
    risk_spent: float = 0.0
    step_risk: float = 0.0
    met_boundary: dict[str, float] = field(default_factory=dict)  # id -> its encounter's steps (kept)
    flown_boundary: dict[str, float] = field(default_factory=dict)  # id -> of them, flown (kept)
    met_folded: float = 0.0    # ... of the ids folded away when there were more than _MET_MAX
    flown_folded: float = 0.0
    # the vehicle this step (world position and velocity) for the hard limits; and what they did
    now_pos_vel: tuple[F64, F64] | None = None
    hard_limit: str = ""


_MET_MAX = 256  # risk = flight: obstacles kept by id in the flight's ledger of encounters


class SmpcController:
    """The stochastic MPC of the paper (sections II-V), step by step."""

    def __init__(self, config: ControllerConfig, mission: Mission,
                 backend: SparseBackend | DenseBackend | None = None) -> None:
        self.cfg = config
        self.mission = mission
        self.model = PredictionModel(config.model, config.params, config.roll_time_constant_s,
                                     config.pitch_time_constant_s)
        self.problem = SmpcProblem(self.model, config.horizon, config.mpc_dt_s, config.max_obstacles,
                                   config.weights, config.bounds, config.input_blocks, config.hover_thrust_normalized)
        self.qp = make_qp(self.problem, backend or make_backend(config))
        b = config.bounds
        self._tilt_normals = tilt_polygon_normals(b.tilt_polygon_sides).tolist()  # (phi, theta) per edge
        self._tilt_apothem = b.max_tilt_rad * math.cos(math.pi / b.tilt_polygon_sides)
        vb = config.bounds.max_vel_m_s
        self._hard_v_max = config.hard_limits.speed_margin * np.array([vb[0], vb[0], vb[1]])
        self._box_lo = np.asarray(config.bounds_min_enu_m, float)
        self._box_hi = np.asarray(config.bounds_max_enu_m, float)
        self._dt_rate = config.mpc_dt_s  # the time since the last command (set each step)
        self._acc_cap = b.max_thrust_normalized * GRAVITY_M_S2 / config.hover_thrust_normalized  # thrust cap, m/s^2
        self.mem = _Memory()
        self._stage_t: F64 = config.mpc_dt_s * np.arange(config.horizon + 1, dtype=np.float64)
        chance.tightening_factor(config.risk.delta)  # raises for a delta outside (0, 0.5]: at construction
        self._stages_ahead = np.arange(1, config.horizon + 1)
        self._near_stages = max(1, int(round(1.0 / config.mpc_dt_s)))
        vb, tilt = config.bounds.max_vel_m_s, config.bounds.max_tilt_rad
        lay = self.problem.layout
        hi = lay.soft_columns(position=config.bounds_max_enu_m, velocity=(vb[0], vb[0], vb[1]), tilt=tilt)
        lo = lay.soft_columns(position=config.bounds_min_enu_m, velocity=(-vb[0], -vb[0], -vb[1]), tilt=-tilt)
        self._soft_lo, self._soft_hi = np.tile(lo, (config.horizon, 1)), np.tile(hi, (config.horizon, 1))
        self._soft_pos = lay.soft_column_of(lay.states.pos)  # the position columns of the soft bounds
        self._min_angle_rad = math.radians(config.obstacles.dead_ahead_min_angle_deg)
        self._cos_min_angle, self._sin_min_angle = math.cos(self._min_angle_rad), math.sin(self._min_angle_rad)
        # risk = flight: the path's horizontal points every ~1 m and their progress times
        self._path_xy, self._path_t_list = mission.points[::4, :2].copy(), mission.times[::4].tolist()
        # per obstacle considered at the last rows: a'mu + r_obs and sqrt(a' Sigma a), (K, N)
        self._risk_base: F64 = np.zeros((0, config.horizon))
        self._risk_sigma: F64 = np.zeros((0, config.horizon))

    @property
    def stage_offsets_s(self) -> F64:
        """Times ahead of now of stages k = 1..N, for the tracker's predictions."""
        return self._stage_t[1:].copy()

    def reset(self) -> None:
        self.mem = _Memory()

    # ------------------------------------------------------------------------------------
    def step(self, t: float, state: VehicleState, predictions: Sequence[ObstaclePrediction] = (),
             speed_scale: float = 1.0) -> StepResult:
        """One control step. speed_scale in [0, 1] slows the mission's clock (0: stop where
        the reference is), for a silent obstacle feed."""
        cfg, mem, N = self.cfg, self.mem, self.cfg.horizon
        sc = _clamp(float(speed_scale), 0.0, 1.0)
        dt_tick = 0.0 if mem.t is None else _clamp(t - mem.t, 0.0, 1.0)
        mem.t = t
        p0 = np.asarray(state.pos_enu_m, dtype=float)
        mem.now_pos_vel, mem.hard_limit = (p0, np.asarray(state.vel_enu_m_s, dtype=float)), ""

        # progress along the mission: advances in time, never far from the vehicle
        tau_proj = self.mission.project(p0, 0.0 if mem.tau is None else mem.tau)
        tau = tau_proj if mem.tau is None else mem.tau + dt_tick * sc
        mem.tau = tau = _clamp(tau, tau_proj - cfg.reference.lead_s, tau_proj + max(cfg.reference.lead_s * sc, 0.05))
        ref = self.mission.sample(tau + self._stage_t * sc)
        if sc < 1.0:
            ref = Reference(ref.pos_enu_m, ref.vel_enu_m_s * sc, ref.acc_enu_m_s2 * sc * sc)

        yaw = self._yaw(tau, dt_tick)
        self.qp.set_yaw(yaw)

        phi, theta, psi_meas = euler_zxy_from_quat(state.q_enu_flu)
        psi_dev = frames.wrap_pi(psi_meas - yaw)

        # integral action, frozen while held off the reference or on the ground
        err = p0 - ref.pos_enu_m[0]
        airborne = state.armed and state.landed is not True
        frozen = (not airborne) or mem.held or math.sqrt(float(err @ err)) > cfg.reference.integral_freeze_distance_m
        if not frozen:
            lim = cfg.reference.integral_limit
            mem.integral = np.minimum(np.maximum(mem.integral + dt_tick * err, -lim), lim)

        x0 = self.model.state_from(np.zeros(3), np.asarray(state.vel_enu_m_s), phi, theta, psi_dev,
                                   np.asarray(state.rates_flu_rad_s))
        z0 = np.concatenate([x0, mem.integral])
        self.qp.set_initial(z0)
        # the first command changes from the last one (at the start: the attitude flown) at most
        # at its rate over this tick
        first = mem.command is None
        cmd = np.array([_clamp(phi, -1.0, 1.0), _clamp(theta, -1.0, 1.0), 0.0]) if mem.command is None else mem.command
        mem.command = cmd
        self._dt_rate = cfg.mpc_dt_s if first else dt_tick
        if cfg.model == "attitude":  # brought inside the bounds, so that the first input has room
            self.qp.set_previous_input(self._shape(float(cmd[0]), float(cmd[1]), float(cmd[2]), dt=math.inf),
                                       self._dt_rate)

        # references in the QP frame (centred on the current position)
        rel = ref.pos_enu_m - p0
        if cfg.reference.cross_track_max_m > 0.0:
            rel = mk.clamp_cross_track(rel, ref.vel_enu_m_s, cfg.reference.cross_track_max_m)
        att_ref, u_ref = self.model.reference(ref.acc_enu_m_s2, ref.vel_enu_m_s, yaw)
        lay = self.problem.layout
        sts = lay.states
        z_ref = np.zeros((N + 1, lay.nz))
        z_ref[:, sts.pos], z_ref[:, sts.vel], z_ref[:, sts.tilt] = rel, ref.vel_enu_m_s, att_ref
        self.qp.set_reference(z_ref, u_ref[:N])
        c = np.zeros((N, lay.nz))
        c[:, lay.integral] = -self.problem.dt_s * rel[:N]   # i_{k+1} = i_k + dt (p_k - r_k)
        self.qp.set_affine(c)

        # soft bounds: environment box, altitude floor (below the reference), speed, tilt
        lo, hi = self._soft_lo.copy(), self._soft_hi.copy()   # world bounds; speed and tilt set
        pc = self._soft_pos
        lo[:, pc] -= p0
        hi[:, pc] -= p0
        floor = np.minimum(cfg.altitude_floor_m, ref.pos_enu_m[1:, 2] - 0.5)
        up = pc.start + 2
        lo[:, up] = np.maximum(lo[:, up], floor - p0[2])
        self.qp.set_soft_bounds(lo, hi)

        ids, a, b = self._obstacle_rows(t, p0, tau, predictions)
        sol = self.qp.solve()
        if cfg.obstacles.linearization == "converged" and ids:
            ids, a, b, sol = self._converge(t, p0, tau, predictions, ids, a, b, sol)
        if sol.ok and sol.x is not None:
            return self._accept(t, state, p0, yaw, tau, ref.pos_enu_m[0], frozen, ids, a, b, sol)
        return self._fallback(t, state, p0, yaw, tau, ref.pos_enu_m[0], frozen, ids, sol)

    def _converge(self, t: float, p0: F64, tau: float, predictions: Sequence[ObstaclePrediction],
                  ids: tuple[str, ...], a: F64, b: F64, sol: QpSolution
                  ) -> tuple[tuple[str, ...], F64, F64, QpSolution]:
        """Sequential convex programming: the half-spaces re-linearized at the plan just found
        until it moves less than scp_tolerance_m (or scp_max_iterations); a failed re-solve
        keeps the last good plan."""
        pos = self.model.states.pos
        for _ in range(self.cfg.obstacles.scp_max_iterations):
            if not sol.ok or sol.x is None:
                break
            lin = self.qp.states(sol.x)[1:, pos][:, :2] + p0[:2]
            ids2, a2, b2 = self._obstacle_rows(t, p0, tau, predictions, lin=lin)
            sol2 = self.qp.solve()
            if not sol2.ok or sol2.x is None:
                break
            moved = float(np.max(np.abs(self.qp.states(sol2.x)[1:, pos][:, :2] + p0[:2] - lin)))
            ids, a, b, sol = ids2, a2, b2, sol2
            if moved < self.cfg.obstacles.scp_tolerance_m:
                break
        return ids, a, b, sol

    # ------------------------------------------------------------------------------------
    def _yaw(self, tau: float, dt_tick: float) -> float:
        cfg, mem = self.cfg, self.mem
        if cfg.reference.yaw_policy == "fixed":
            want = cfg.reference.yaw_enu_rad
        else:
            d = self.mission.direction_xy(tau)
            want = math.atan2(d[1], d[0])
        if mem.yaw is None:
            mem.yaw = want
        else:
            step = cfg.reference.yaw_rate_limit_rad_s * dt_tick
            mem.yaw = frames.wrap_pi(mem.yaw + _clamp(frames.wrap_pi(want - mem.yaw), -step, step))
        return mem.yaw

    def _lin_points(self, t: float, p0: F64) -> F64:
        """Horizontal linearization point per stage k = 1..N (world)."""
        N = self.cfg.horizon
        plan = self.mem.plan
        if self.cfg.obstacles.linearization == "current" or plan is None or t - self.mem.plan_t > 1.0:
            return np.tile(p0[:2], (N, 1))
        # previous plan, shifted by the time since it was made
        shift = max((t - plan.t) / plan.dt_s, 0.0)
        whole = int(shift)
        frac = shift - whole
        i0 = np.minimum(self._stages_ahead + whole, N)                  # stages 1..N, shifted
        i1 = np.minimum(i0 + 1, N)
        xy = plan.positions_enu_m
        return (1.0 - frac) * xy[i0, 0:2] + frac * xy[i1, 0:2]

    def _obstacle_rows(self, t: float, p0: F64, tau: float, predictions: Sequence[ObstaclePrediction],
                       lin: F64 | None = None) -> tuple[tuple[str, ...], F64, F64]:
        cfg, N, M = self.cfg, self.cfg.horizon, self.cfg.max_obstacles
        a_all = np.zeros((M, N, 2))
        b_all = np.zeros((M, N))
        active = np.zeros(M, dtype=bool)
        if M == 0 or not predictions:
            self.qp.set_obstacles(a_all, b_all, active)
            return (), a_all, b_all
        if lin is None:
            lin = self._lin_points(t, p0)
        n_pred = len(predictions)
        # each prediction over exactly N stages: its last held if it has fewer, its first N if more
        mu, sig = np.empty((n_pred, N, 2)), np.empty((n_pred, N, 2, 2))
        for i, pr in enumerate(predictions):
            h = slice(None) if pr.stages == N else np.minimum(np.arange(N), pr.stages - 1)
            mu[i], sig[i] = pr.means_enu_m[h], pr.covs_enu_m2[h]
        if cfg.obstacles.covariance_source == "fixed":
            sig[:] = np.asarray(cfg.obstacles.fixed_covariance_m2)
        rad = np.array([pr.radius_m for pr in predictions])
        lin = np.ascontiguousarray(lin, dtype=float)
        off, dist, clearance = ck.clearances(lin, mu, rad)                     # (K, N, 2), (K, N), (K,)
        sel = np.argsort(clearance)[:M]
        dx, dy = chance.unit_direction(self.mission.direction_xy(tau))
        mu_s, sig_s, rad_s = mu[sel], sig[sel], rad[sel]                      # (K, N, 2), (K, N, 2, 2), (K,)
        ids = [predictions[j].obstacle_id for j in sel]
        prev_sides = np.array([self.mem.sides.get(oid, 0.0) for oid in ids])
        # the passing sides, the unit normals (steered round an obstacle dead ahead: eq. 4's
        # linearization) and a' Sigma a (eq. 6), in one compiled call
        sides, a, spread_raw = ck.normals_and_spread(p0[:2], mu_s, sig_s, off[sel], dist[sel], lin, dx, dy,
                                                     np.array([-dy, dx]), prev_sides, cfg.obstacles.side_hysteresis_m,
                                                     self._min_angle_rad, self._cos_min_angle, self._sin_min_angle)
        # remember the sides of the obstacles considered now, forget the others
        self.mem.sides = dict(zip(ids, sides.tolist(), strict=True))
        spread, sigma, sig_obs = ck.spreads(spread_raw)  # sig_obs: each obstacle's along its normals (median)
        deltas: float | F64
        if cfg.risk.mode == "flight":
            ahead = self._ahead(tau, mu[:, 0], rad)
            rest = int(np.count_nonzero(ahead)) - int(np.count_nonzero(ahead[sel]))  # to pass, not in the QP
            deltas = self._flight_deltas(ids, ahead[sel], rest, sig_obs)
            if cfg.risk.gap_width_m > 0.0 and n_pred > 1:
                deltas = self._gap_floor(deltas, sel, mu[:, 0], rad, sig_obs)
        else:
            deltas = self._row_deltas(ids, spread)
        # eq. 5-6: b = a' mu + r_obs + r_safe + Phi^-1(1 - delta) sqrt(a' Sigma a), per obstacle's delta
        z = np.broadcast_to(chance.back_off_factors(deltas), (len(ids), 1)).ravel()  # one per obstacle
        b, self._risk_base = ck.offsets(a, mu_s, rad_s, cfg.obstacles.r_safe_m, z, spread_raw)
        self._risk_sigma = sigma
        k = len(ids)
        now = self.mem.now_pos_vel
        b_rel = ck.relative_offsets(a, b, p0[:2], now[1][:2] if now is not None else p0[:2], self._stage_t[1:],
                                    cfg.obstacles.recovery_acc_m_s2 if now is not None else 0.0)
        a_all[:k], b_all[:k], active[:k] = a, b_rel, True
        self.qp.set_obstacles(a_all, b_all, active, ids)
        return tuple(ids), a_all[:len(ids)], b_all[:len(ids)]

    def _row_deltas(self, ids: list[str], spread: F64) -> float | F64:
        """delta per obstacle: the configured one, or (risk = obstacle) the budget of each
        obstacle spread over the boundary steps of its encounter (Boole: the probability of
        any collision step is at most their sum), each turned into the row's delta by the
        obstacle's spread along its normals (chance.row_delta_for_collision_risk)."""
        cfg = self.cfg
        if cfg.risk.mode == "stage":
            return cfg.risk.delta
        n0 = cfg.risk.initial_boundary_s / cfg.mpc_dt_s
        n_b = np.array([self.mem.encounters.get(oid, (0.0, n0))[1] for oid in ids])
        sigma = np.sqrt(ck.row_median(spread))
        d = chance.row_delta_for_collision_risk(cfg.risk.per_obstacle / np.maximum(n_b, 1.0), sigma,
                                                cfg.obstacles.r_safe_m)
        return np.minimum(d, cfg.risk.delta)[:, None]  # never riskier than the per-stage delta

    def _ahead(self, tau: float, means_xy: F64, radii: F64) -> NDArray[np.bool_]:
        """risk = flight: the obstacles whose edge is within risk_corridor_m of the rest of
        the path (from progress tau to the goal): the ones the flight has still to pass."""
        pts = self._path_xy[bisect.bisect_left(self._path_t_list, tau - 1e-9):]  # times sorted: a view
        if len(pts) == 0:
            pts = self._path_xy[-1:]
        d2 = ck.nearest_d2(np.ascontiguousarray(means_xy), pts)
        return np.asarray(np.sqrt(d2) - radii <= self.cfg.risk.corridor_m + self.cfg.obstacles.r_safe_m)

    def _flight_deltas(self, ids: list[str], ahead: NDArray[np.bool_], rest: int, sig: F64) -> F64:
        """risk = flight (risk allocation): the flight's budget, less its reserve, spread evenly
        over the boundary steps of the whole flight, so that their collision probabilities sum to it (the
        expected collision steps are the sum over steps; Boole bounds any collision by it).
        The flight's boundary steps: of each obstacle met so far, its encounter (executed and
        planned, never decreasing); of one ahead, at least risk_flight_encounter_s; of one
        ahead that the QP does not consider yet, that assumption. Re-allocated every step as
        the plan shows encounters longer than assumed or obstacles come into the corridor.
        Each row's delta from the obstacle's spread (chance.row_delta_for_collision_risk)."""
        cfg, mem = self.cfg, self.mem
        n_enc = cfg.risk.flight_encounter_s / cfg.mpc_dt_s
        met, flown = mem.met_boundary, mem.flown_boundary
        for i, oid in enumerate(ids):
            done, total = mem.encounters.get(oid, (0.0, 0.0))
            met[oid] = max(met.get(oid, 0.0), total, n_enc if ahead[i] else 0.0)
            flown[oid] = max(flown.get(oid, 0.0), done)
        if len(met) > _MET_MAX:  # a flood of ids: the ones not considered now are folded into sums
            now = set(ids)
            for oid in [o for o in met if o not in now]:
                mem.met_folded += met.pop(oid)
                mem.flown_folded += flown.pop(oid, 0.0)
        steps = mem.met_folded + sum(met.values()) + float(rest) * n_enc
        budget = (1.0 - cfg.risk.reserve) * cfg.risk.per_flight   # what the plan may spend
        even = budget / max(steps, 1.0)
        # the ledger's feedback: a flight that has spent more than its share so far (the plan
        # lags a tightening, an obstacle jumps) spreads what is left over the steps to come;
        # never above the even share, never below a tenth of it
        to_come = max(steps - mem.flown_folded - sum(flown.values()), n_enc)
        mem.step_risk = min(even, max((budget - mem.risk_spent) / to_come, 0.1 * even))
        d = chance.row_delta_for_collision_risk(np.full(len(ids), mem.step_risk), sig, cfg.obstacles.r_safe_m)
        return np.minimum(d, cfg.risk.delta)[:, None]

    def _gap_floor(self, deltas: F64, sel: NDArray[np.int64], means_xy: F64, radii: F64, sig: F64) -> F64:
        """risk = flight: each considered obstacle's row delta raised so that its back-off is at
        most half of what its nearest neighbour leaves (the gap between their edges, less
        2 r_safe and risk_gap_width_m): a share too small for a gap would close it, and the plan,
        held only by the QP's slack, is pulled through it (environment 2)."""
        cfg = self.cfg
        room = ck.gap_room(np.ascontiguousarray(means_xy), radii, sel, cfg.obstacles.r_safe_m, cfg.risk.gap_width_m)
        floor = np.where(room > 0.0, chance.row_delta_for_back_off(room, sig), 0.0)
        return np.maximum(deltas, np.minimum(floor, cfg.risk.delta)[:, None])

    def _count_encounters(self, ids: tuple[str, ...], boundary: NDArray[np.bool_], dt_tick: float) -> None:
        """risk = obstacle or flight: the boundary steps of each obstacle's encounter, from this plan."""
        enc = self.mem.encounters
        # the obstacle mode's assumed encounter; the flight mode keeps its assumption apart
        n0 = self.cfg.risk.initial_boundary_s / self.cfg.mpc_dt_s if self.cfg.risk.mode == "obstacle" else 0.0
        out: dict[str, list[float]] = {}
        now, steps = boundary[:, 0].tolist(), np.count_nonzero(boundary, axis=1).tolist()
        for oid, on, n_steps in zip(ids, now, steps, strict=True):
            done, total = enc.get(oid, [0.0, n0])
            if on:
                done += dt_tick / self.cfg.mpc_dt_s
            out[oid] = [done, max(total, done + float(n_steps))]
        self.mem.encounters = out  # the obstacles considered now; the others are forgotten

    def _spend(self, next_xy: F64, a_next: F64, dt_tick: float) -> None:
        """The ledger (read by risk = flight): the expected collision steps of this tick: at the plan's next stage,
        each considered obstacle's probability of reaching within r_obs (chance.collision_probability),
        per MPC step flown."""
        margin = a_next @ next_xy - self._risk_base[:, 0]
        p = chance.collision_probability(margin, self._risk_sigma[:, 0])
        self.mem.risk_spent += float(p.sum()) * dt_tick / self.cfg.mpc_dt_s

    def _shape(self, phi: float, theta: float, a_z: float, dt: float) -> F64:
        """A command the airframe can follow, whatever produced it (the QP satisfies this by
        construction; fallbacks and the full model are brought into it): roll and pitch inside
        the tilt polygon, each changed from the last command by at most its rate over dt, the
        thrust under its cap with that tilt."""
        b = self.cfg.bounds
        prev = self.mem.command
        if prev is not None and math.isfinite(dt):
            st = b.max_tilt_rate_rad_s * dt + 1e-9
            phi = _clamp(phi, prev[0] - st, prev[0] + st)
            theta = _clamp(theta, prev[1] - st, prev[1] + st)
            sa = b.max_acc_z_rate_m_s3 * dt + 1e-9
            a_z = _clamp(a_z, prev[2] - sa, prev[2] + sa)
        gauge = max(n0 * phi + n1 * theta for n0, n1 in self._tilt_normals) / self._tilt_apothem
        if gauge > 1.0:  # radially back onto the polygon
            phi, theta = phi / gauge, theta / gauge
        lo_az = b.acc_z_range_m_s2[0]
        a_z = _clamp(a_z, lo_az, max(lo_az, self._acc_cap * math.cos(phi) * math.cos(theta) - GRAVITY_M_S2))
        return np.array([phi, theta, a_z])

    def _hard_limit(self, phi: float, theta: float, a_z: float, yaw: float) -> tuple[float, float, float]:
        """The command with its acceleration clipped to the hard speed and box limits
        (limits.py), in the small-angle map of eq. (3) linearized at yaw (model.reference's)."""
        lim, now = self.cfg.hard_limits, self.mem.now_pos_vel
        if not lim.enabled or now is None:
            return phi, theta, a_z
        pos, vel = now
        g, c, s = GRAVITY_M_S2, math.cos(yaw), math.sin(yaw)
        drag = self.cfg.params.drag_coefficient / self.cfg.params.mass_kg
        acc = np.array([g * (s * phi + c * theta), g * (s * theta - c * phi), a_z]) - drag * vel
        out, why = limits.limit_acceleration(acc, pos, vel, self._hard_v_max, self._box_lo, self._box_hi, lim,
                                             max(self._dt_rate, 1e-3))
        if not why:
            return phi, theta, a_z
        self.mem.hard_limit = why
        need = out + drag * vel
        return (s * need[0] - c * need[1]) / g, (c * need[0] + s * need[1]) / g, float(out[2])

    def _command(self, phi: float, theta: float, a_z: float, yaw: float, rates: F64 | None = None) -> Setpoint:
        """The setpoint of a shaped command (within the hard limits, then the airframe's);
        remembered as the last command."""
        phi, theta, a_z = self._hard_limit(phi, theta, a_z, yaw)
        cmd = self._shape(phi, theta, a_z, self._dt_rate)
        self.mem.command = cmd
        phi, theta, a_z = float(cmd[0]), float(cmd[1]), float(cmd[2])
        p = self.cfg.params
        # eq. (1): the collective thrust that gives vertical acceleration a_z at this tilt
        thrust_n = _clamp(p.mass_kg * (GRAVITY_M_S2 + a_z) / max(math.cos(phi) * math.cos(theta), 0.5),
                          0.0, p.max_thrust_n)
        norm = _clamp(self.cfg.hover_thrust_normalized * thrust_n / p.hover_thrust_n, 0.0,
                      self.cfg.bounds.max_thrust_normalized)
        return Setpoint(quat_zxy(phi, theta, yaw), thrust_n, norm, rates)

    def _accept(self, t: float, state: VehicleState, p0: F64, yaw: float, tau: float, r0: F64,
                frozen: bool, ids: tuple[str, ...], a: F64, b: F64, sol: QpSolution) -> StepResult:
        assert sol.x is not None
        cfg, qp, mem = self.cfg, self.qp, self.mem
        zs, us = qp.states(sol.x), qp.inputs(sol.x)
        sts = self.model.states
        pos = zs[:, sts.pos] + p0
        if cfg.model == "attitude":
            sp = self._command(float(us[0, 0]), float(us[0, 1]), float(us[0, 2]), yaw)
        else:
            # the plan's attitude one attitude-loop lag ahead: the autopilot needs that long to get there
            s = float(np.clip(cfg.full_setpoint_lead_s / cfg.mpc_dt_s, 1.0, cfg.horizon))
            i0 = int(np.floor(s))
            i1 = min(i0 + 1, cfg.horizon)
            w1 = s - i0
            att = (1 - w1) * zs[i0, sts.attitude] + w1 * zs[i1, sts.attitude]
            sp = self._command(float(att[0]), float(att[1]), float(us[0, 0]) / cfg.params.mass_kg,
                               yaw + float(att[2]))
        att = np.zeros((cfg.horizon + 1, 3))
        att[:, :sts.attitude.stop - sts.attitude.start] = zs[:, sts.attitude]
        plan = Plan(t, cfg.mpc_dt_s, pos, zs[:, sts.vel].copy(), us.copy(), att)
        mem.plan, mem.plan_t = plan, t
        mem.failures = 0
        n = len(ids)
        slack_o = qp.obstacle_slacks(sol.x)[:n]
        rows_active = 0
        rows = None
        if n:
            px = sts.pos.start
            _, b_world, tight, inside, boundary, rows_active, held = ck.plan_rows(
                a, b, np.ascontiguousarray(zs[1:, px:px + 2]), p0[:2], self._near_stages)
            rows = ObstacleRows(ids, a.copy(), b_world, tight, inside)
            if cfg.risk.mode != "stage":
                self._count_encounters(ids, boundary, self._dt_rate)
            # the ledger of expected collision steps, in every mode (only the flight budget reads it)
            self._spend(zs[1, px:px + 2] + p0[:2], a[:, 0], self._dt_rate)
            # held off the reference by an obstacle in the near future: freeze integrators
            mem.held = bool(held)
        else:
            mem.held = False
        soft = qp.soft_slacks(sol.x)
        diag = Diagnostics(status=sol.status, ok=True, iterations=sol.iterations, solve_time_s=sol.solve_time_s,
                           fallback="none", failures=0, obstacles_considered=n, obstacle_rows_active=rows_active,
                           obstacle_slack_max=max(float(slack_o.max()), 0.0) if n else 0.0,
                           soft_slack_max=max(float(soft.max()), 0.0), progress_s=tau, yaw_enu_rad=yaw,
                           integral=mem.integral.copy(), integral_frozen=frozen, reference_enu_m=r0.copy(),
                           obstacle_ids=ids, hard_limit=mem.hard_limit, risk_spent=mem.risk_spent,
                           step_risk=mem.step_risk)
        return StepResult(sp, plan, diag, rows)

    def _fallback(self, t: float, state: VehicleState, p0: F64, yaw: float, tau: float, r0: F64,
                  frozen: bool, ids: tuple[str, ...], sol: QpSolution) -> StepResult:
        """Solver failure: the previous plan shifted, then a braking hover. Never NaN."""
        cfg, mem, N = self.cfg, self.mem, self.cfg.horizon
        mem.failures += 1
        plan = mem.plan
        g = GRAVITY_M_S2
        use_shift = plan is not None and mem.failures < cfg.max_failures and t - plan.t < N * cfg.mpc_dt_s
        if use_shift and plan is not None:
            k = int(min(N - 1, round((t - plan.t) / plan.dt_s)))
            u = plan.inputs[k]
            if cfg.model == "attitude":
                sp = self._command(float(u[0]), float(u[1]), float(u[2]), yaw)
            else:  # the plan's attitude at that stage, its thrust
                att = plan.attitudes[min(k + 1, N)]
                sp = self._command(float(att[0]), float(att[1]), float(u[0]) / cfg.params.mass_kg,
                                   yaw + float(att[2]))
            mode: Literal["shifted", "brake"] = "shifted"
            out_plan = plan
        else:
            v = np.asarray(state.vel_enu_m_s)
            acc = -1.0 * v  # decelerate at 1 m/s^2 per m/s, level out
            c, s = np.cos(yaw), np.sin(yaw)
            lim = np.deg2rad(15.0)
            theta = float(np.clip((c * acc[0] + s * acc[1]) / g, -lim, lim))
            phi = float(np.clip((s * acc[0] - c * acc[1]) / g, -lim, lim))
            sp = self._command(phi, theta, float(np.clip(acc[2], -2.0, 2.0)), yaw)
            mode = "brake"
            out_plan = Plan(t, cfg.mpc_dt_s, np.tile(p0, (N + 1, 1)), np.zeros((N + 1, 3)),
                            np.zeros((N, self.model.nu)), np.zeros((N + 1, 3)))
        diag = Diagnostics(status=sol.status, ok=False, iterations=sol.iterations, solve_time_s=sol.solve_time_s,
                           fallback=mode, failures=mem.failures, obstacles_considered=len(ids),
                           obstacle_rows_active=0, obstacle_slack_max=np.nan, soft_slack_max=np.nan, progress_s=tau,
                           yaw_enu_rad=yaw, integral=mem.integral.copy(), integral_frozen=frozen,
                           reference_enu_m=r0.copy(), obstacle_ids=ids, hard_limit=mem.hard_limit,
                           risk_spent=mem.risk_spent, step_risk=mem.step_risk)
        return StepResult(sp, out_plan, diag)
