"""The SMPC's quadratic program as a problem, apart from how it is solved.

`SmpcProblem` holds what does not change from step to step: the model, the horizon, the
weights, the bounds, the move blocks, the index layout, the yaw rotation and the Riccati
terminal cost. `QpForm` is what both formulations share: the per-step values (`set_*`),
reading a solution, and `solve()`, which `SparseQp` (sparse.py) and `CondensedQp`
(condensed.py) implement with the backend interface each really needs.

The QP (paper eq. 10, with the chance constraints of eq. 8 as half-spaces, chance.py):
    min  sum_k (z_k - r_k)' Q (z_k - r_k) + (z_N - r_N)' P_N (z_N - r_N)
         + sum_k (u_k - u_ref_k)' R (u_k - u_ref_k) + sum_k (u_k - u_{k-1})' R_d (u_k - u_{k-1})
         + rho_obstacle sum sigma + rho_soft sum eps + slack_quadratic |[sigma, eps]|^2
    s.t. z_0 = measured; z_{k+1} = Az z_k + Bz u_k + c_k; hard input bounds; u_k = u_{k-1}
         inside a move block; obstacle half-spaces a' p_k + sigma_j >= b; soft bounds
         lo - eps <= s_k <= hi + eps; command rows G v <= h (attitude model); slacks >= 0.
in a frame centred on the current position. Yaw changes turn the yaw-0 matrices (set_yaw).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import solve_discrete_are

from smpc_offboard.contracts.tomlconf import ConfigError, spec
from smpc_offboard.core.model import GRAVITY_M_S2, PredictionModel
from smpc_offboard.core.qp.layout import QpLayout

F64 = NDArray[np.float64]
INF = np.inf


@dataclass(frozen=True)
class QpSolution:
    x: F64 | None              # the sparse form's decision vector (QpLayout), whatever the form
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    objective_value: float | Callable[[], float]  # a callable is evaluated when read

    @property
    def objective(self) -> float:
        """1/2 x'Px + q'x of the sparse form (nan when not solved)."""
        v = self.objective_value
        return float(v()) if callable(v) else float(v)


@dataclass(frozen=True)
class QpWeights:
    q_pos: tuple[float, float] = (1.0, 4.0)       # horizontal, vertical
    q_vel: tuple[float, float] = (0.4, 0.8)
    q_att: float = 0.5
    q_int: tuple[float, float] = (0.1, 0.4)
    q_yaw: float = 1.0                            # full model
    q_rates: float = 0.02                         # full model
    r_att: float = 3.0                            # attitude model: roll/pitch commands
    r_thrust: float = 0.3                         # attitude model: vertical acceleration
    r_full: tuple[float, float] = (0.02, 50.0)    # full model: thrust (N), moments (N m)
    r_att_rate: float = 5.0                       # attitude model: change of roll/pitch command between inputs
    r_thrust_rate: float = 0.3                    # attitude model: change of vertical acceleration between inputs
    rho_obstacle: float = 2000.0
    rho_soft: float = 500.0
    slack_quadratic: float = 1.0


@dataclass(frozen=True)
class QpBounds:
    max_tilt_rad: float = spec(math.radians(35.0), gt=0.0, lt=1.2,
                               doc="combined tilt of the attitude command (a polygon inscribed in the cone)")
    tilt_polygon_sides: int = spec(8, ge=4, le=32, doc="sides of the tilt polygon (vertices on the roll, pitch axes)")
    max_thrust_normalized: float = spec(0.8, gt=0.1, le=1.0,
                                        doc="collective thrust cap, leaving the rest for attitude control")
    max_tilt_rate_rad_s: float = spec(2.0, gt=0.0, doc="change of the roll and pitch commands, per axis")
    max_acc_z_rate_m_s3: float = spec(30.0, gt=0.0, doc="change of the vertical-acceleration command")
    acc_z_range_m_s2: tuple[float, float] = (-7.0, 7.0)
    max_moment_n_m: tuple[float, float, float] = (1.5, 1.5, 0.3)
    max_vel_m_s: tuple[float, float] = (6.0, 3.0)  # horizontal per axis, vertical
    speed_polygon_sides: int = spec(
        0, ge=0, le=32, doc="0: the horizontal speed bounded per axis only (up to sqrt(2) max_vel_m_s[0] "
        "diagonally); 4..32: also as a norm, by a polygon inscribed in the circle max_vel_m_s[0] (PX4's "
        "MPC_XY_VEL_MAX is a norm)")
    max_rate_rad_s: float = 3.0

    def __post_init__(self) -> None:
        if 0 < self.speed_polygon_sides < 4:
            raise ConfigError([("speed_polygon_sides", f"0 (off) or 4..32, got {self.speed_polygon_sides}")])


def resolve_blocks(lengths: Sequence[int], n_stages: int) -> tuple[int, ...]:
    """Move-blocking lengths fitted to the horizon: taken in order until they cover it (the
    last one cut), the last stretched if they fall short; () holds no input (all length 1)."""
    if not lengths:
        return (1,) * n_stages
    out: list[int] = []
    left = n_stages
    for n in lengths:
        if n < 1:
            raise ValueError(f"input block lengths must be >= 1, got {n}")
        if left == 0:
            break
        out.append(min(n, left))
        left -= out[-1]
    if left:
        out[-1] += left
    return tuple(out)


def tilt_polygon_normals(sides: int) -> F64:
    """Edge normals (sides, 2) over (phi, theta) of a regular polygon with its vertices on
    the axes, so that a pure roll or pitch reaches the full bound."""
    ang = (np.arange(sides) + 0.5) * (2.0 * math.pi / sides)
    return np.column_stack([np.cos(ang), np.sin(ang)])


def speed_rows(bounds: QpBounds) -> tuple[F64, float]:
    """Rows n_s' v_xy <= h on each stage's horizontal velocity (QP frame): the regular polygon
    with speed_polygon_sides sides inscribed in the circle |v_xy| <= max_vel_m_s[0], its
    vertices on the axes (the per-axis box's corners cut off). Soft, with the velocity
    group's slack. No rows when speed_polygon_sides is 0."""
    sides = bounds.speed_polygon_sides
    if sides == 0:
        return np.zeros((0, 2)), 0.0
    return tilt_polygon_normals(sides), float(bounds.max_vel_m_s[0] * math.cos(math.pi / sides))


def command_rows(bounds: QpBounds, hover_thrust_normalized: float, blocks: Sequence[int],
                 dt_s: float) -> tuple[F64, F64]:
    """Rows G v <= h on the block inputs v = [phi, theta, a_z] per block of the attitude
    model: the commands an airframe can follow, by construction.

    - tilt: the polygon inscribed in the cone |(phi, theta)| <= max_tilt (its vertices on
      the circle), which bounds the true tilt too, since cos(tilt) = cos(phi) cos(theta)
      >= cos(|(phi, theta)|);
    - thrust: the normalized thrust hover * (g + a_z) / (g cos phi cos theta) stays under
      max_thrust_normalized: g + a_z <= a_cap (1 - kappa |(phi, theta)|), the chord of the
      cosine from 0 to max_tilt below it, |(phi, theta)| bounded by the polygon's gauge
      max_i n_i'(phi, theta) / cos(pi / sides);
    - rate: between consecutive blocks, each input changes by at most its rate times the
      time between the blocks' middles.
    """
    n_moves, nu = len(blocks), 3
    r = bounds.max_tilt_rad
    sides = bounds.tilt_polygon_sides
    normals = tilt_polygon_normals(sides)
    cos_half = math.cos(math.pi / sides)
    a_cap = bounds.max_thrust_normalized * GRAVITY_M_S2 / hover_thrust_normalized   # the thrust cap as specific force
    kappa = (1.0 - math.cos(r)) / r
    rows: list[F64] = []
    rhs: list[float] = []
    for j in range(n_moves):
        c = j * nu
        for n in normals:
            g = np.zeros(n_moves * nu)
            g[c:c + 2] = n
            rows.append(g)
            rhs.append(r * cos_half)
            g = np.zeros(n_moves * nu)
            g[c:c + 2] = a_cap * kappa / cos_half * n
            g[c + 2] = 1.0
            rows.append(g)
            rhs.append(a_cap - GRAVITY_M_S2)
    rate = np.array([bounds.max_tilt_rate_rad_s, bounds.max_tilt_rate_rad_s, bounds.max_acc_z_rate_m_s3])
    for j in range(1, n_moves):
        gap = 0.5 * (blocks[j - 1] + blocks[j]) * dt_s
        for i in range(nu):
            for sign in (1.0, -1.0):
                g = np.zeros(n_moves * nu)
                g[j * nu + i], g[(j - 1) * nu + i] = sign, -sign
                rows.append(g)
                rhs.append(float(rate[i] * gap))
    return np.array(rows), np.array(rhs)


class SmpcProblem:
    """What one SMPC configuration's QP is, at every step: model, horizon, weights, bounds,
    move blocks, layout; the yaw rotation and the Riccati terminal cost."""

    def __init__(self, model: PredictionModel, n_stages: int, dt_s: float, max_obstacles: int,
                 weights: QpWeights, bounds: QpBounds, input_blocks: Sequence[int] = (),
                 hover_thrust_normalized: float = 0.5) -> None:
        self.model, self.n_stages, self.dt_s, self.max_obstacles = model, n_stages, dt_s, max_obstacles
        self.weights, self.bounds, self.hover_thrust_normalized = weights, bounds, hover_thrust_normalized
        self.layout = QpLayout(model.states, model.nu, n_stages, max_obstacles)
        self.blocks = resolve_blocks(input_blocks, n_stages)
        self.block_of_stage = np.repeat(np.arange(len(self.blocks)), self.blocks)
        self.block_start = np.concatenate([[0], np.cumsum(self.blocks)[:-1]]).astype(np.int64)
        nu = model.nu
        # the attitude model's commands: tilt polygon, thrust cap and rate rows (command_rows),
        # the change between inputs penalized, the first input within a tick's rate of the last
        if model.kind == "attitude":
            if bounds.max_thrust_normalized * GRAVITY_M_S2 / hover_thrust_normalized - GRAVITY_M_S2 < 0.5:
                raise ValueError(f"max_thrust_normalized {bounds.max_thrust_normalized} leaves no climb authority "
                                 f"with a hover thrust of {hover_thrust_normalized}")
            self.command_g, self.command_h = command_rows(bounds, hover_thrust_normalized, self.blocks, dt_s)
            self.r_rate = np.array([weights.r_att_rate, weights.r_att_rate, weights.r_thrust_rate])
            self.tick_rate = np.array([bounds.max_tilt_rate_rad_s, bounds.max_tilt_rate_rad_s,
                                       bounds.max_acc_z_rate_m_s3])
        else:
            self.command_g, self.command_h = np.zeros((0, len(self.blocks) * nu)), np.zeros(0)
            self.r_rate = np.zeros(nu)
            self.tick_rate = np.full(nu, INF)
        self.speed_normals, self.speed_h = speed_rows(bounds)
        self._input_bounds = self._make_input_bounds()
        self.q_stage = self._stage_q()
        self.r_stage = self._stage_r()
        self.az0, self.bz0 = self.augmented(0.0)
        self.p_terminal0 = self.terminal_cost(0.0)

    @property
    def n_moves(self) -> int:
        """Input blocks: the number of distinct inputs over the horizon."""
        return len(self.blocks)

    @property
    def nx(self) -> int:
        return self.layout.nx

    @property
    def nu(self) -> int:
        return self.layout.nu

    @property
    def nz(self) -> int:
        return self.layout.nz

    def _stage_q(self) -> F64:
        w, s, lay = self.weights, self.model.states, self.layout
        q = np.zeros(lay.nz)
        q[s.pos] = (w.q_pos[0], w.q_pos[0], w.q_pos[1])
        q[s.vel] = (w.q_vel[0], w.q_vel[0], w.q_vel[1])
        q[s.tilt] = w.q_att
        if s.yaw is not None and s.rates is not None:
            q[s.yaw] = w.q_yaw
            q[s.rates] = w.q_rates
        q[lay.integral] = (w.q_int[0], w.q_int[0], w.q_int[1])
        return q

    def _stage_r(self) -> F64:
        w = self.weights
        if self.model.kind == "attitude":
            return np.array([w.r_att, w.r_att, w.r_thrust])
        return np.array([w.r_full[0], w.r_full[1], w.r_full[1], w.r_full[1]])

    def input_bounds(self) -> tuple[F64, F64]:
        """The hard bounds of every input (read-only: made once, read every step)."""
        return self._input_bounds

    def _make_input_bounds(self) -> tuple[F64, F64]:
        b = self.bounds
        if self.model.kind == "attitude":
            t = b.max_tilt_rad
            lo, hi = np.array([-t, -t, b.acc_z_range_m_s2[0]]), np.array([t, t, b.acc_z_range_m_s2[1]])
        else:
            m = self.model.params.mass_kg
            mm = np.asarray(b.max_moment_n_m)
            lo, hi = np.array([m * b.acc_z_range_m_s2[0], *(-mm)]), np.array([m * b.acc_z_range_m_s2[1], *mm])
        lo.setflags(write=False)
        hi.setflags(write=False)
        return lo, hi

    def augmented(self, psi: float) -> tuple[F64, F64]:
        """(Az, Bz) of the state-and-integral system at yaw psi (the paper's eq. 3 linearized
        about hover, zero-order hold, with the integrators i_{k+1} = i_k + dt p_k)."""
        ad, bd = self.model.discrete(psi, self.dt_s)
        lay = self.layout
        az = np.zeros((lay.nz, lay.nz))
        az[:lay.nx, :lay.nx] = ad
        az[lay.integral, self.model.states.pos] = self.dt_s * np.eye(3)
        az[lay.integral, lay.integral] = np.eye(3)
        bz = np.zeros((lay.nz, lay.nu))
        bz[:lay.nx] = bd
        return az, bz

    def terminal_cost(self, psi: float) -> F64:
        """Riccati solution of the controllable state-and-integral error system."""
        az, bz = self.augmented(psi)
        return np.asarray(solve_discrete_are(az, bz, np.diag(self.q_stage), np.diag(self.r_stage)))

    def lqr_gain(self, psi: float) -> F64:
        az, bz = self.augmented(psi)
        p = self.terminal_cost(psi)
        r = np.diag(self.r_stage)
        return np.asarray(np.linalg.solve(r + bz.T @ p @ bz, bz.T @ p @ az))

    def yaw_rotation(self, psi: float) -> F64:
        """T(psi), (nz, nz): turns the horizontal pairs of position, velocity and integral by
        psi. Az(psi) = T Az(0) T', Bz(psi) = T Bz(0), P(psi) = T P(0) T' (tested): the cost
        weighs east and north alike, so the model at psi is the yaw-0 model seen turned."""
        c, s = math.cos(psi), math.sin(psi)
        t = np.eye(self.nz)
        for i in self.layout.horizontal_pairs:
            t[i, i], t[i, i + 1], t[i + 1, i], t[i + 1, i + 1] = c, -s, s, c
        return t


class QpForm(ABC):
    """One formulation of an SmpcProblem: the per-step values, solve(), reading a solution.

    The per-step values are kept as given; a formulation writes them into its own matrices
    when it solves (`load` copies them from another form, for checking one against another).
    """

    def __init__(self, problem: SmpcProblem) -> None:
        self.problem = problem
        p, N, nz, nu, M = problem, problem.n_stages, problem.nz, problem.nu, problem.max_obstacles
        self.layout = p.layout
        self.psi = math.nan
        self.p_terminal = p.p_terminal0
        self.z0 = np.zeros(nz)
        self.known_terms = np.zeros((N, nz))
        self.known_terms_int_only = True
        self.z_ref, self.u_ref = np.zeros((N + 1, nz)), np.zeros((N, nu))
        self.soft_lo = np.full((N, p.layout.n_soft), -INF)
        self.soft_hi = np.full((N, p.layout.n_soft), INF)
        self.obstacle_a, self.obstacle_b = np.zeros((M, N, 2)), np.zeros((M, N))
        self.obstacle_active = np.zeros(M, dtype=bool)
        self.obstacle_keys: tuple[Hashable, ...] = ()
        self.u_prev: F64 | None = None
        self.u_prev_dt_s = 0.0
        self.last_solution: QpSolution | None = None

    # --- per step --------------------------------------------------------------------------
    def set_yaw(self, psi: float) -> None:
        """Re-linearize about hover at yaw psi (only when it changed): nothing is
        re-discretized or re-solved, the yaw-0 matrices are turned."""
        if abs(psi - self.psi) < 1e-9:
            return
        self.psi = psi
        t = self.problem.yaw_rotation(psi)
        self.p_terminal = t @ self.problem.p_terminal0 @ t.T
        self._turned(t)

    def set_obstacles(self, a: F64, b: F64, active: NDArray[np.bool_], keys: Sequence[Hashable] = ()) -> None:
        """a: (M, N, 2) normals, b: (M, N) offsets in the QP frame, active: (M,); keys name
        the obstacle in each slot (slots are re-sorted each step) for the solver's warm start."""
        self.obstacle_a, self.obstacle_b, self.obstacle_active = a, b, active
        self.obstacle_keys = tuple(keys)
        self._changed("obstacles")

    def set_initial(self, z0: F64) -> None:
        self.z0 = np.array(z0, dtype=float)
        self._changed("initial")

    def set_affine(self, c: F64) -> None:
        """c: (N, nz), the known terms of the dynamics (the reference in the integrators)."""
        self.known_terms = np.array(c, dtype=float)
        self.known_terms_int_only = not self.known_terms[:, :self.problem.nx].any()
        self._changed("affine")

    def set_reference(self, z_ref: F64, u_ref: F64) -> None:
        """z_ref: (N+1, nz), u_ref: (N, nu) in the QP frame."""
        self.z_ref, self.u_ref = z_ref, u_ref
        self._changed("reference")

    def set_previous_input(self, u_prev: F64 | None, dt_s: float = 0.0) -> None:
        """The command sent last, dt_s ago: the first input changes from it by at most its
        rate times dt_s, and the change is penalized (r_att_rate, r_thrust_rate). None: free."""
        self.u_prev = None if u_prev is None else np.array(u_prev, dtype=float)
        self.u_prev_dt_s = max(float(dt_s), 0.0)
        self._changed("reference")
        self._changed("previous")

    def set_soft_bounds(self, lo: F64, hi: F64) -> None:
        """lo, hi: (N, n_soft) bounds on the soft-bounded states (layout.soft_states) per stage
        k = 1..N, in the QP frame."""
        self.soft_lo, self.soft_hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
        self._changed("soft")

    def load(self, other: QpForm) -> None:
        """Take every per-step value of another form of the same problem."""
        self.set_yaw(other.psi)
        self.set_initial(other.z0)
        self.set_affine(other.known_terms)
        self.set_reference(other.z_ref, other.u_ref)
        self.set_previous_input(other.u_prev, other.u_prev_dt_s)
        self.set_soft_bounds(other.soft_lo, other.soft_hi)
        self.set_obstacles(other.obstacle_a, other.obstacle_b, other.obstacle_active, other.obstacle_keys)

    def first_input_bounds(self) -> tuple[F64, F64]:
        """Bounds of the first input: the hard ones, within a tick's rate of the last command."""
        lo, hi = self.problem.input_bounds()
        up = self.u_prev
        if up is None:
            return lo, hi
        step = self.problem.tick_rate * self.u_prev_dt_s
        lo2, hi2 = np.maximum(lo, up - step), np.minimum(hi, up + step)
        return np.minimum(lo2, hi2), np.maximum(lo2, hi2)  # never crossed (u_prev outside the box)

    def constant_cost(self) -> float:
        """The cost's constant part, which the QP's objective leaves out."""
        p, zr, ur, N = self.problem, self.z_ref, self.u_ref, self.problem.n_stages
        up = self.u_prev
        prev = 0.0 if up is None else float(np.sum(p.r_rate * up ** 2))
        return float(np.sum(p.q_stage * zr[:N] ** 2) + zr[N] @ self.p_terminal @ zr[N]
                     + np.sum(p.r_stage * ur ** 2)) + prev

    @abstractmethod
    def solve(self) -> QpSolution: ...

    def _changed(self, what: str) -> None:  # noqa: B027 (a hook: the sparse form tracks what to rewrite)
        """Hook: a per-step value changed."""

    @abstractmethod
    def _turned(self, t: F64) -> None:
        """The yaw changed to that of T = yaw_rotation(psi)."""

    # --- reading a solution ------------------------------------------------------------------
    def states(self, x: F64) -> F64:
        return x[:self.layout.u0].reshape(self.problem.n_stages + 1, self.problem.nz)

    def inputs(self, x: F64) -> F64:
        lay = self.layout
        return x[lay.u0:lay.sigma0].reshape(self.problem.n_stages, self.problem.nu)

    def obstacle_slacks(self, x: F64) -> F64:
        return x[self.layout.sigma0:self.layout.eps0]

    def soft_slacks(self, x: F64) -> F64:
        return x[self.layout.eps0:self.layout.n_var]
