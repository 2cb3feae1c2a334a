"""The SMPC quadratic program: built once with fixed sparsity, updated in place each step.

Decision vector (sparse form, in a frame centred on the current position):
    z_0..z_N   augmented states [x_k; i_k] (model state and position-error integral)
    u_0..u_{N-1} inputs
    sigma_j    obstacle slacks, one per obstacle slot (its largest violation over the
               horizon), exact L1 penalty plus a small quadratic term (keeps the
               condensed Hessian positive definite)
    eps_c      soft-bound slacks, one per category: position box/floor, velocity, attitude
Constraints: z_0 = measured; z_{k+1} = Az z_k + Bz u_k + c_k; hard input bounds; u_k = u_{k-1}
inside a move block; obstacle half-spaces a^T p_k + sigma >= b; soft bounds
lo - eps <= s_k <= hi + eps; slacks >= 0.

The solver sits behind `QpBackend`: DAQP on the condensed form (inputs of the blocks and the
slacks only; the controller's default), OSQP on the sparse form, Clarabel for tests and
benchmarks. Yaw changes turn the yaw-0 matrices (see `set_yaw`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg import solve_discrete_are

from .model import GRAVITY_M_S2, PredictionModel
from .tomlconf import spec

F64 = NDArray[np.float64]
INF = np.inf


@dataclass(frozen=True)
class QpSolution:
    x: F64 | None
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


class QpBackend(Protocol):
    """The wire to a QP solver: minimize 1/2 x'Px + q'x s.t. l <= Ax <= u."""

    name: str

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None: ...

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None: ...

    def solve(self, warm_x: F64 | None) -> QpSolution: ...


class OsqpBackend:
    name = "osqp"

    def __init__(self, eps_abs: float = 1e-3, eps_rel: float = 1e-3, max_iter: int = 4000,
                 polish: bool = False, time_limit_s: float = 0.0) -> None:
        import osqp

        self._osqp = osqp
        self.settings = dict(eps_abs=eps_abs, eps_rel=eps_rel, max_iter=max_iter,
                             polishing=polish, warm_starting=True, verbose=False,
                             adaptive_rho=True, check_termination=10)
        if time_limit_s > 0:
            self.settings["time_limit"] = time_limit_s
        self.solver: Any = None

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None:
        s = self._osqp.OSQP()
        s.setup(p, q, a, l, u, **self.settings)
        self.solver = s

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None:
        kw: dict[str, F64] = {"q": q, "l": l, "u": u}
        if a_data is not None:
            kw["Ax"] = a_data
        if p_data is not None:
            kw["Px"] = p_data
        assert self.solver is not None
        self.solver.update(**kw)  # type: ignore[attr-defined]

    def solve(self, warm_x: F64 | None) -> QpSolution:
        s = self.solver
        assert s is not None
        r = s.solve(raise_error=False)  # type: ignore[attr-defined]
        st = int(r.info.status_val)
        solved = st in (1, 2)  # SOLVED, SOLVED_INACCURATE
        if st == -2 and r.x is not None and float(r.info.prim_res) < 1e-2:  # max iterations
            solved = True
        x = None if r.x is None else np.asarray(r.x)
        if x is not None and not np.all(np.isfinite(x)):
            solved, x = False, None
        return QpSolution(x if solved else None, solved, str(r.info.status), int(r.info.iter),
                          float(r.info.run_time), float(r.info.obj_val) if solved else np.nan)


class ClarabelBackend:
    """An interior-point peer (test-only reference and benchmark). Re-set-up every solve."""

    name = "clarabel"

    def __init__(self, tol: float = 1e-9) -> None:
        self.tol = tol
        self.p: sp.csc_matrix | None = None

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None:
        self.p, self.q, self.a, self.l, self.u = p.copy(), q.copy(), a.copy(), l.copy(), u.copy()

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None:
        self.q, self.l, self.u = q.copy(), l.copy(), u.copy()
        if a_data is not None:
            self.a.data[:] = a_data
        if p_data is not None:
            assert self.p is not None
            self.p.data[:] = p_data

    def solve(self, warm_x: F64 | None) -> QpSolution:
        import clarabel

        assert self.p is not None
        a, l, u = self.a, self.l, self.u
        eq = np.isfinite(l) & np.isfinite(u) & (np.abs(u - l) < 1e-12)
        up = np.isfinite(u) & ~eq
        lo = np.isfinite(l) & ~eq
        a_all = sp.vstack([a[eq], a[up], -a[lo]]).tocsc()
        b_all = np.concatenate([u[eq], u[up], -l[lo]])
        cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + lo.sum()))]
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = self.tol
        pu = sp.triu(self.p).tocsc()
        solver = clarabel.DefaultSolver(pu, self.q, a_all, b_all, cones, st)
        r = solver.solve()
        ok = str(r.status) in ("Solved", "AlmostSolved")
        x = np.asarray(r.x) if ok else None
        return QpSolution(x, ok, str(r.status), int(r.iterations), float(r.solve_time),
                          float(r.obj_val) if ok else np.nan)


DAQP_STATUS = {1: "solved", 2: "solved soft", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial set"}
DENSE_INF = 1e30  # DAQP's infinity
DAQP_UPPER, DAQP_LOWER = 1, 3  # DAQP's sense flags of an active upper / lower bound


class DaqpBackend:
    """Dual active-set (DAQP) on the condensed QP: inputs and slacks only.

    The condensed Hessian is fixed (it does not even change with the yaw), so DAQP's
    workspaces are kept and only the rows, bounds and linear cost are updated: its Cholesky
    factor is computed once per workspace, and again only if set_hessian() is called. A
    workspace has a fixed row count, so there is one per power of two (8, 16, 32, ...) and a
    problem's rows are padded with free rows up to its size.
    """

    name = "daqp"
    dense = True

    def __init__(self, primal_tol: float = 1e-6, iter_limit: int = 2000) -> None:
        import daqp

        self._daqp = daqp
        self.primal_tol, self.iter_limit = primal_tol, iter_limit
        self._h: F64 | None = None
        self._h_version = 0
        self._slots: dict[int, _DaqpSlot] = {}

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None:
        pass  # the condensed problem is fed by SmpcQp through set_hessian and solve_dense

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None:
        pass

    def solve(self, warm_x: F64 | None) -> QpSolution:  # the sparse path is never used
        raise NotImplementedError("DaqpBackend solves condensed problems: SmpcQp.solve() calls solve_dense")

    def set_hessian(self, h: F64) -> None:
        self._h = np.ascontiguousarray(h, dtype=np.float64)
        self._h_version += 1

    def solve_dense(self, f: F64, a: F64, bu: F64, bl: F64,
                    active_guess: NDArray[np.int32] | None = None) -> tuple[F64 | None, bool, str, int, float]:
        """min 1/2 w'Hw + f'w s.t. bl <= [w; a w] <= bu (the first len(w) bounds are simple).

        active_guess: per bound (simple ones first, then the rows), 0 free, DAQP_UPPER or
        DAQP_LOWER to start it active (a wrong guess costs an iteration, a right one saves one)."""
        h = self._h
        if h is None:
            raise RuntimeError("set_hessian() first")
        n, k = h.shape[0], a.shape[0]
        cap = 8
        while cap < k:
            cap *= 2
        slot = self._slots.get(cap)
        if slot is None:
            model = self._daqp.Model()
            model.settings = {"primal_tol": self.primal_tol, "iter_limit": self.iter_limit}
            slot = self._slots[cap] = _DaqpSlot(model, n, cap)
        slot.a[:k] = a
        slot.a[k:] = 0.0
        slot.bu[:n + k], slot.bu[n + k:] = bu, DENSE_INF
        slot.bl[:n + k], slot.bl[n + k:] = bl, -DENSE_INF
        slot.sense[:] = 0
        if active_guess is not None:
            slot.sense[:len(active_guess)] = active_guess
        if slot.h_version == 0:
            flag, _ = slot.model.setup(h, f, slot.a, slot.bu, slot.bl, slot.sense)
            if flag < 0:
                return None, False, f"daqp setup {flag}", 0, 0.0
        elif slot.h_version != self._h_version:
            slot.model.update(H=h, f=f, A=slot.a, bupper=slot.bu, blower=slot.bl, sense=slot.sense)
        else:
            slot.model.update(f=f, A=slot.a, bupper=slot.bu, blower=slot.bl, sense=slot.sense)
        slot.h_version = self._h_version
        x, _fval, flag, info = slot.model.solve()
        ok = flag in (1, 2) and x is not None and math.isfinite(float(np.dot(x, x)))  # NaN and inf spread
        return (np.array(x) if ok else None, ok, DAQP_STATUS.get(int(flag), f"daqp {flag}"),
                int(info.get("iterations", 0)), float(info.get("solve_time", 0.0)))


class _DaqpSlot:
    """One DAQP workspace with room for `rows` general rows, and its padded buffers."""

    def __init__(self, model: Any, n: int, rows: int) -> None:
        self.model = model
        self.a = np.zeros((rows, n))
        self.bu = np.full(n + rows, DENSE_INF)
        self.bl = np.full(n + rows, -DENSE_INF)
        self.sense = np.zeros(n + rows, dtype=np.int32)  # cold start: no active-set guess
        self.h_version = 0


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


def command_rows(bounds: QpBounds, hover_thrust: float, blocks: Sequence[int], dt_s: float) -> tuple[F64, F64]:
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
    a_cap = bounds.max_thrust_normalized * GRAVITY_M_S2 / hover_thrust   # the thrust cap as specific force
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


def _csc_with_slots(rows: F64, cols: F64, vals: F64, shape: tuple[int, int]) -> tuple[sp.csc_matrix, NDArray[np.int64]]:
    """CSC matrix keeping every triplet as a stored entry (zeros too), and where each went."""
    n = len(rows)
    ids = np.arange(1, n + 1, dtype=np.float64)
    m = sp.csc_matrix((ids, (rows, cols)), shape=shape)
    m.sort_indices()
    if m.nnz != n:
        raise AssertionError("duplicate entries in the QP pattern")
    perm = m.data.astype(np.int64) - 1
    pos = np.empty(n, dtype=np.int64)
    pos[perm] = np.arange(n)
    out = sp.csc_matrix((np.asarray(vals, float)[perm], m.indices.copy(), m.indptr.copy()), shape=shape)
    return out, pos


class _Triplets:
    def __init__(self) -> None:
        self.r: list[NDArray[np.int64]] = []
        self.c: list[NDArray[np.int64]] = []
        self.v: list[F64] = []
        self.n = 0

    def add(self, rows: object, cols: object, vals: object) -> NDArray[np.int64]:
        r = np.atleast_1d(np.asarray(rows, dtype=np.int64)).ravel()
        c = np.atleast_1d(np.asarray(cols, dtype=np.int64)).ravel()
        v = np.broadcast_to(np.asarray(vals, dtype=float), r.shape).ravel().copy()
        idx = np.arange(self.n, self.n + len(r))
        self.r.append(r)
        self.c.append(c)
        self.v.append(v)
        self.n += len(r)
        return idx

    def arrays(self) -> tuple[F64, F64, F64]:
        return (np.concatenate(self.r), np.concatenate(self.c), np.concatenate(self.v))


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
    max_rate_rad_s: float = 3.0


class SmpcQp:
    """The QP of one SMPC configuration; `stage` methods set the per-step values."""

    N_SOFT = 3  # position, velocity, attitude slack per stage
    # condensed solve: how near its bound (at the previous solution shifted) a row must be to
    # be in the first guess of the rows that bind; a missed row costs one more DAQP round
    ROW_MARGIN_OBSTACLE_M = 0.3
    ROW_MARGIN_SOFT = (0.3, 0.3, 0.05)  # position m, velocity m/s, tilt rad
    ROW_MARGIN_COMMAND = 0.05           # command rows (rad, m/s^2)

    def __init__(self, model: PredictionModel, n_stages: int, dt_s: float, max_obstacles: int,
                 weights: QpWeights, bounds: QpBounds, backend: QpBackend,
                 input_blocks: Sequence[int] = (), hover_thrust: float = 0.5) -> None:
        self.model, self.N, self.dt, self.M = model, n_stages, dt_s, max_obstacles
        self.w, self.bounds, self.backend = weights, bounds, backend
        self.blocks = resolve_blocks(input_blocks, n_stages)
        self.block_of_stage = np.repeat(np.arange(len(self.blocks)), self.blocks)
        self.block_start = np.concatenate([[0], np.cumsum(self.blocks)[:-1]]).astype(np.int64)
        # the attitude model's commands: tilt polygon, thrust cap and rate rows (command_rows),
        # the change between inputs penalized, the first input within a tick's rate of the last
        if model.kind == "attitude":
            if bounds.max_thrust_normalized * GRAVITY_M_S2 / hover_thrust - GRAVITY_M_S2 < 0.5:
                raise ValueError(f"max_thrust_normalized {bounds.max_thrust_normalized} leaves no climb authority "
                                 f"with a hover thrust of {hover_thrust}")
            self._g_cmd, self._h_cmd = command_rows(bounds, hover_thrust, self.blocks, dt_s)
            self._r_rate = np.array([weights.r_att_rate, weights.r_att_rate, weights.r_thrust_rate])
            self._tick_rate = np.array([bounds.max_tilt_rate_rad_s, bounds.max_tilt_rate_rad_s,
                                        bounds.max_acc_z_rate_m_s3])
        else:
            self._g_cmd, self._h_cmd = np.zeros((0, len(self.blocks) * model.nu)), np.zeros(0)
            self._r_rate = np.zeros(model.nu)
            self._tick_rate = np.full(model.nu, INF)
        self._u_prev: F64 | None = None
        self._u_prev_dt = 0.0
        nx, nu, N, M = model.nx, model.nu, n_stages, max_obstacles
        nz = nx + 3
        self.nx, self.nu, self.nz = nx, nu, nz
        # variable offsets
        self.oz = 0
        self.ou = (N + 1) * nz
        self.os = self.ou + N * nu
        self.oe = self.os + M
        self.nvar = self.oe + self.N_SOFT
        self._psi = np.nan
        self._w_prev: F64 | None = None
        self._stale: set[str] = set()  # sparse-form values set but not yet written
        self.last_solution: QpSolution | None = None
        self._obs_keys: tuple[Hashable, ...] = ()
        self._active_prev_obs: dict[Hashable, NDArray[np.bool_]] = {}
        self._active_prev_soft = np.zeros(2 * n_stages * 8, dtype=bool)
        self.dense_rows_used = 0
        self._build()

    @property
    def n_moves(self) -> int:
        """Input blocks: the number of distinct inputs over the horizon."""
        return len(self.blocks)

    # --- indices -------------------------------------------------------------------------
    def zi(self, k: int, j: int | NDArray[np.int64] = 0) -> NDArray[np.int64]:
        return np.asarray(self.oz + k * self.nz + np.asarray(j), dtype=np.int64)

    def ui(self, k: int, j: int | NDArray[np.int64] = 0) -> NDArray[np.int64]:
        return np.asarray(self.ou + k * self.nu + np.asarray(j), dtype=np.int64)

    def _stage_q(self) -> F64:
        w, nx = self.w, self.nx
        q = np.zeros(self.nz)
        q[0:2], q[2] = w.q_pos[0], w.q_pos[1]
        q[3:5], q[5] = w.q_vel[0], w.q_vel[1]
        q[6:8] = w.q_att
        if self.model.kind == "full":
            q[8] = w.q_yaw
            q[9:12] = w.q_rates
        q[nx:nx + 2], q[nx + 2] = w.q_int[0], w.q_int[1]
        return q

    def _stage_r(self) -> F64:
        w = self.w
        if self.model.kind == "attitude":
            return np.array([w.r_att, w.r_att, w.r_thrust])
        return np.array([w.r_full[0], w.r_full[1], w.r_full[1], w.r_full[1]])

    def augmented(self, psi: float) -> tuple[F64, F64]:
        """(Az, Bz) of the state-and-integral system at yaw psi."""
        ad, bd = self.model.discrete(psi, self.dt)
        nx, nz = self.nx, self.nz
        az = np.zeros((nz, nz))
        az[:nx, :nx] = ad
        az[nx:, 0:3] = self.dt * np.eye(3)
        az[nx:, nx:] = np.eye(3)
        bz = np.zeros((nz, self.nu))
        bz[:nx] = bd
        return az, bz

    def terminal_cost(self, psi: float) -> F64:
        """Riccati solution of the controllable state-and-integral error system."""
        az, bz = self.augmented(psi)
        return np.asarray(solve_discrete_are(az, bz, np.diag(self._stage_q()), np.diag(self._stage_r())))

    def lqr_gain(self, psi: float) -> F64:
        az, bz = self.augmented(psi)
        p = self.terminal_cost(psi)
        r = np.diag(self._stage_r())
        return np.asarray(np.linalg.solve(r + bz.T @ p @ bz, bz.T @ p @ az))

    # --- build ---------------------------------------------------------------------------
    def _build(self) -> None:
        N, M, nz, nu = self.N, self.M, self.nz, self.nu
        # pattern of Az/Bz over yaw
        probes = [self.augmented(p) for p in (0.0, 0.7, 2.3)]
        az_pat = np.any([np.abs(a) > 1e-15 for a, _ in probes], axis=0)
        bz_pat = np.any([np.abs(b) > 1e-15 for _, b in probes], axis=0)
        self._az_pat, self._bz_pat = az_pat, bz_pat
        az_r, az_c = np.nonzero(az_pat)
        bz_r, bz_c = np.nonzero(bz_pat)

        # cost: P = 2 blockdiag(Q,...,Q, P_N; R...), upper triangle
        qd, rd = self._stage_q(), self._stage_r()
        tp = _Triplets()
        for k in range(N):
            tp.add(self.zi(k, np.arange(nz)), self.zi(k, np.arange(nz)), 2.0 * qd)
        iu = np.triu_indices(nz)
        self._p_term_slots = tp.add(self.zi(N, iu[0]), self.zi(N, iu[1]), 0.0)
        self._p_term_iu = iu
        # input cost, and the change between stages sum_k (u_k - u_{k-1})' Rd (u_k - u_{k-1}),
        # u_{-1} the last command (its linear part is set with it)
        rr = self._r_rate
        for k in range(N):
            n_terms = (1.0 if k < N - 1 else 0.0) + 1.0
            tp.add(self.ui(k, np.arange(nu)), self.ui(k, np.arange(nu)), 2.0 * (rd + n_terms * rr))
        if rr.any():
            for k in range(1, N):
                tp.add(self.ui(k - 1, np.arange(nu)), self.ui(k, np.arange(nu)), -2.0 * rr)
        ns = M + self.N_SOFT
        tp.add(self.os + np.arange(ns), self.os + np.arange(ns), 2.0 * self.w.slack_quadratic)
        pr, pc, pv = tp.arrays()
        self._P, self._p_pos = _csc_with_slots(pr, pc, pv, (self.nvar, self.nvar))
        self._qvec = np.zeros(self.nvar)
        self._qvec[self.os:self.os + M] = self.w.rho_obstacle
        self._qvec[self.oe:] = self.w.rho_soft
        self._qd, self._rd = qd, rd

        # constraints
        ta = _Triplets()
        row = 0
        # initial condition and dynamics
        ta.add(row + np.arange(nz), self.zi(0, np.arange(nz)), 1.0)
        row += nz
        self._az_slots, self._bz_slots = [], []
        self.r_dyn = row
        for k in range(N):
            r0 = row + k * nz
            ta.add(r0 + np.arange(nz), self.zi(k + 1, np.arange(nz)), 1.0)
            # -Az z_k: diagonal of Az shares no slot with +I of z_{k+1} (different columns)
            self._az_slots.append(ta.add(r0 + az_r, self.zi(k, az_c), 0.0))
            self._bz_slots.append(ta.add(r0 + bz_r, self.ui(k, bz_c), 0.0))
        row += N * nz
        # inputs (hard)
        self.r_u = row
        for k in range(N):
            ta.add(row + k * nu + np.arange(nu), self.ui(k, np.arange(nu)), 1.0)
        row += N * nu
        # move blocking: u_k = u_{k-1} inside a block
        self.r_blk = row
        for k in (np.flatnonzero(np.diff(self.block_of_stage) == 0) + 1).tolist():
            ta.add(row + np.arange(nu), self.ui(k, np.arange(nu)), 1.0)
            ta.add(row + np.arange(nu), self.ui(k - 1, np.arange(nu)), -1.0)
            row += nu
        self.r_blk_end = row
        # obstacles: a_x x_k + a_y y_k + sigma_jk >= b   (k = 1..N)
        self.r_obs = row
        obs_x, obs_y = np.zeros((M, N), np.int64), np.zeros((M, N), np.int64)
        for j in range(M):
            for k in range(N):
                r = row + j * N + k
                obs_x[j, k] = ta.add(r, self.zi(k + 1, 0), 0.0)[0]
                obs_y[j, k] = ta.add(r, self.zi(k + 1, 1), 0.0)[0]
                ta.add(r, self.os + j, 1.0)
        self._obs_x, self._obs_y = obs_x, obs_y
        row += M * N
        self.r_sig = row
        ta.add(row + np.arange(M), self.os + np.arange(M), 1.0)
        row += M
        # soft bounds per stage k = 1..N: position (3), velocity (3), attitude (2)
        self.r_soft = row
        soft_idx = [np.arange(0, 3), np.arange(3, 6), np.arange(6, 8)]
        self._soft_rows: list[tuple[int, int]] = []
        for k in range(N):
            for cat, idx in enumerate(soft_idx):
                e = self.oe + cat
                n = len(idx)
                ta.add(row + np.arange(n), self.zi(k + 1, idx), 1.0)    # s + eps >= lo
                ta.add(row + np.arange(n), np.full(n, e), 1.0)
                ta.add(row + n + np.arange(n), self.zi(k + 1, idx), 1.0)  # s - eps <= hi
                ta.add(row + n + np.arange(n), np.full(n, e), -1.0)
                self._soft_rows.append((row, n))
                row += 2 * n
        self.r_eps = row
        ta.add(row + np.arange(self.N_SOFT), self.oe + np.arange(self.N_SOFT), 1.0)
        row += self.N_SOFT
        # command rows over the block inputs, on each block's first stage
        self.r_cmd = row
        for i, g in enumerate(self._g_cmd):
            cols = np.flatnonzero(g)
            blk, inp = np.divmod(cols, nu)
            ta.add(np.full(len(cols), row + i), self.ou + self.block_start[blk] * nu + inp, g[cols])
        row += len(self._g_cmd)
        self.nrow = row
        ar, ac, av = ta.arrays()
        self._A, self._a_pos = _csc_with_slots(ar, ac, av, (row, self.nvar))
        self._l = np.full(row, -INF)
        self._u = np.full(row, INF)
        self._l[self.r_sig:self.r_soft] = 0.0
        self._l[self.r_eps:self.r_cmd] = 0.0
        self._l[self.r_blk:self.r_blk_end] = 0.0
        self._u[self.r_blk:self.r_blk_end] = 0.0
        self._u[self.r_cmd:] = self._h_cmd
        # hard input bounds
        lo_u, hi_u = self.input_bounds()
        self._l[self.r_u:self.r_u + N * nu] = np.tile(lo_u, N)
        self._u[self.r_u:self.r_u + N * nu] = np.tile(hi_u, N)
        self._obs = (np.zeros((M, N, 2)), np.zeros((M, N)), np.zeros(M, dtype=bool))
        self._z0 = np.zeros(nz)
        self._c = np.zeros((N, nz))
        self._c_int_only = True
        self._zr, self._ur = np.zeros((N + 1, nz)), np.zeros((N, nu))
        self._soft = (np.full((N, 8), -INF), np.full((N, 8), INF))
        self._soft_lo_idx = np.concatenate([np.arange(r, r + n) for r, n in self._soft_rows])
        self._soft_hi_idx = np.concatenate([np.arange(r + n, r + 2 * n) for r, n in self._soft_rows])
        # the model, its Riccati matrix and the condensed form at yaw 0; other yaws turn them
        self._az0, self._bz0 = self.augmented(0.0)
        self._p0 = self.terminal_cost(0.0)
        if getattr(self.backend, "dense", False):
            self._condense_base()
        self.set_yaw(0.0)
        self._sync_sparse()
        self.backend.setup(self._P, self._qvec, self._A, self._l, self._u)
        self._dirty_a = self._dirty_p = False

    def input_bounds(self) -> tuple[F64, F64]:
        b = self.bounds
        if self.model.kind == "attitude":
            t = b.max_tilt_rad
            return (np.array([-t, -t, b.acc_z_range_m_s2[0]]), np.array([t, t, b.acc_z_range_m_s2[1]]))
        m = self.model.params.mass_kg
        mm = np.asarray(b.max_moment_n_m)
        return (np.array([m * b.acc_z_range_m_s2[0], *(-mm)]),
                np.array([m * b.acc_z_range_m_s2[1], *mm]))

    # --- per step ------------------------------------------------------------------------
    def set_yaw(self, psi: float) -> None:
        """Re-linearize about hover at yaw psi (only when it changed)."""
        if abs(psi - self._psi) < 1e-9:
            return
        self._psi = psi
        # Yaw only turns the horizontal pairs (the cost weighs x and y alike): the model at psi
        # is the model at 0 seen in a turned frame, so nothing is re-discretized or re-solved
        t = self.yaw_rotation(psi)
        az, bz = t @ self._az0 @ t.T, t @ self._bz0
        azv = -az[self._az_pat]
        bzv = -bz[self._bz_pat]
        for s in self._az_slots:
            self._A.data[self._a_pos[s]] = azv
        for s in self._bz_slots:
            self._A.data[self._a_pos[s]] = bzv
        pt = t @ self._p0 @ t.T
        self._P.data[self._p_pos[self._p_term_slots]] = 2.0 * pt[self._p_term_iu]
        self._stale.add("reference")  # its terminal part uses the Riccati matrix
        self.p_terminal = pt
        self._dirty_a = self._dirty_p = True
        if getattr(self.backend, "dense", False):
            self._condense_turn(t)

    def yaw_rotation(self, psi: float) -> F64:
        """T(psi), (nz, nz): turns the horizontal pairs of position, velocity and integral by
        psi. Az(psi) = T Az(0) T', Bz(psi) = T Bz(0), P(psi) = T P(0) T' (tested)."""
        c, s = math.cos(psi), math.sin(psi)
        t = np.eye(self.nz)
        for i in (0, 3, self.nx):
            t[i, i], t[i, i + 1], t[i + 1, i], t[i + 1, i + 1] = c, -s, s, c
        return t

    def set_obstacles(self, a: F64, b: F64, active: NDArray[np.bool_], keys: Sequence[Hashable] = ()) -> None:
        """a: (M, N, 2) normals, b: (M, N) offsets in the QP frame, active: (M,); keys name
        the obstacle in each slot (slots are re-sorted each step) for the solver's warm start."""
        self._obs = (a, b, active)
        self._obs_keys = tuple(keys)
        self._stale.add("obstacles")

    def set_initial(self, z0: F64) -> None:
        self._z0 = np.array(z0, dtype=float)
        self._stale.add("initial")

    def set_affine(self, c: F64) -> None:
        """c: (N, nz), the known terms of the dynamics (the reference in the integrator)."""
        self._c = np.array(c, dtype=float)
        self._c_int_only = not self._c[:, :self.nx].any()
        self._stale.add("affine")

    def set_reference(self, z_ref: F64, u_ref: F64) -> None:
        """z_ref: (N+1, nz), u_ref: (N, nu) in the QP frame."""
        self._zr, self._ur = z_ref, u_ref
        self._stale.add("reference")

    def set_previous_input(self, u_prev: F64 | None, dt_s: float = 0.0) -> None:
        """The command sent last, dt_s ago: the first input changes from it by at most its
        rate times dt_s, and the change is penalized (r_att_rate, r_thrust_rate). None: free."""
        self._u_prev = None if u_prev is None else np.array(u_prev, dtype=float)
        self._u_prev_dt = max(float(dt_s), 0.0)
        self._stale.add("reference")
        self._stale.add("previous")

    def first_input_bounds(self) -> tuple[F64, F64]:
        """Bounds of the first input: the hard ones, within a tick's rate of the last command."""
        lo, hi = self.input_bounds()
        up = self._u_prev
        if up is None:
            return lo, hi
        step = self._tick_rate * self._u_prev_dt
        lo2, hi2 = np.maximum(lo, up - step), np.minimum(hi, up + step)
        return np.minimum(lo2, hi2), np.maximum(lo2, hi2)  # never crossed (u_prev outside the box)

    def constant_cost(self) -> float:
        zr, ur, N = self._zr, self._ur, self.N
        up = self._u_prev
        prev = 0.0 if up is None else float(np.sum(self._r_rate * up ** 2))
        return float(np.sum(self._qd * zr[:N] ** 2) + zr[N] @ self.p_terminal @ zr[N]
                     + np.sum(self._rd * ur ** 2)) + prev

    def set_soft_bounds(self, lo: F64, hi: F64) -> None:
        """lo, hi: (N, 8) bounds on [p(3), v(3), att(2)] per stage k = 1..N (QP frame)."""
        self._soft = (np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))
        self._stale.add("soft")

    # --- the sparse form's vectors, written when someone reads or solves them ----------
    # (the condensed path never reads them: writing them every step would cost it a tenth)
    @property
    def A(self) -> sp.csc_matrix:
        self._sync_sparse()
        return self._A

    @property
    def P(self) -> sp.csc_matrix:
        self._sync_sparse()
        return self._P

    @property
    def l(self) -> F64:  # noqa: E743 (OSQP's name)
        self._sync_sparse()
        return self._l

    @property
    def u(self) -> F64:
        self._sync_sparse()
        return self._u

    @property
    def qvec(self) -> F64:
        self._sync_sparse()
        return self._qvec

    def _sync_sparse(self) -> None:
        stale = self._stale
        if not stale:
            return
        N, nz, nu, M = self.N, self.nz, self.nu, self.M
        A, l, u = self._A, self._l, self._u
        if "obstacles" in stale:
            a, b, active = self._obs
            A.data[self._a_pos[self._obs_x]] = np.where(active[:, None], a[..., 0], 0.0)
            A.data[self._a_pos[self._obs_y]] = np.where(active[:, None], a[..., 1], 0.0)
            l[self.r_obs:self.r_obs + M * N] = np.where(active[:, None], b, -INF).ravel()
            self._dirty_a = True
        if "initial" in stale:
            l[:nz] = u[:nz] = self._z0
        if "affine" in stale:
            r = slice(self.r_dyn, self.r_dyn + N * nz)
            l[r] = u[r] = self._c.ravel()
        if "reference" in stale:
            q, z_ref, u_ref = self._qvec, self._zr, self._ur
            q[:N * nz] = (-2.0 * self._qd * z_ref[:N]).ravel()
            q[N * nz:(N + 1) * nz] = -2.0 * self.p_terminal @ z_ref[N]
            q[self.ou:self.ou + N * nu] = (-2.0 * self._rd * u_ref).ravel()
            if self._u_prev is not None:
                q[self.ou:self.ou + nu] -= 2.0 * self._r_rate * self._u_prev
        if "previous" in stale:
            lo0, hi0 = self.first_input_bounds()
            l[self.r_u:self.r_u + nu], u[self.r_u:self.r_u + nu] = lo0, hi0
        if "soft" in stale:
            lo, hi = self._soft
            l[self._soft_lo_idx] = lo.ravel()
            u[self._soft_hi_idx] = hi.ravel()
        stale.clear()

    # --- condensed form (dense backends) ------------------------------------------------
    def _condense_base(self) -> None:
        """Once, at yaw 0: Z = Phi z0 + Gamma v + Psi C for the stacked states Z = [z_0..z_N]
        (v: an input per block), the condensed Hessian (the same at every yaw) and its
        factorization in the backend."""
        az, bz = self._az0, self._bz0
        N, nz, nu, M = self.N, self.nz, self.nu, self.M
        nU, ns = self.n_moves * nu, M + self.N_SOFT   # decision inputs: one per block
        pw = np.empty((N + 1, nz, nz))
        pw[0] = np.eye(nz)
        for k in range(N):
            pw[k + 1] = az @ pw[k]
        pb = pw[:N] @ bz                                                   # (N, nz, nu)
        # block (k, j) of Gamma is Az^(k-1-j) Bz below the diagonal: one gather, not N^2 products
        kk, jj = np.meshgrid(np.arange(N + 1), np.arange(N), indexing="ij")
        lag = kk - 1 - jj
        below = (lag >= 0)[:, :, None, None]
        gam = np.where(below, pb[np.clip(lag, 0, N - 1)], 0.0)             # (N+1, N, nz, nu)
        psi = np.where(below, pw[np.clip(lag, 0, N)], 0.0)                 # (N+1, N, nz, nz)
        # U = T v: each block's input held over its stages
        t_blk = np.kron(np.eye(self.n_moves)[self.block_of_stage], np.eye(nu))  # (N nu, nU)
        self._t_blk = t_blk
        self._t_avg = np.linalg.solve(t_blk.T @ t_blk, t_blk.T)            # v of the nearest U
        self._phi0 = pw                                                    # (N+1, nz, nz)
        self._gam0 = (gam.transpose(0, 2, 1, 3).reshape((N + 1) * nz, N * nu) @ t_blk).reshape(N + 1, nz, nU)
        self._psim0 = psi.transpose(0, 2, 1, 3).reshape((N + 1) * nz, N, nz)
        # integrator part, laid out for turning: (N+1, nz, N*3) from the left, (..., 3) from the right
        self._psim0_int = np.ascontiguousarray(
            psi[:, :, :, self.nx:].transpose(0, 2, 1, 3).reshape(N + 1, nz, N, 3)).reshape(N + 1, nz, N * 3)
        qbar = np.concatenate([np.tile(self._qd, N), np.zeros(nz)])
        self._qbar, self._rbar = qbar, np.tile(self._rd, N)
        self._tr2 = 2.0 * t_blk.T * self._rbar                              # (nU, N nu)
        g0 = self._gam0.reshape((N + 1) * nz, nU)
        h = np.zeros((nU + ns, nU + ns))
        h[:nU, :nU] = 2.0 * ((g0.T * qbar) @ g0 + self._gam0[N].T @ self._p0 @ self._gam0[N]) + self._tr2 @ t_blk
        # the change between inputs: v_0 - u_prev, then v_j - v_{j-1} (inside a block it is 0)
        d1 = np.eye(self.n_moves) - np.eye(self.n_moves, k=-1)
        dk = np.kron(d1, np.eye(nu))
        h[:nU, :nU] += 2.0 * (dk.T * np.tile(self._r_rate, self.n_moves)) @ dk
        h[nU:, nU:] = 2.0 * self.w.slack_quadratic * np.eye(ns)
        self._h_dense = 0.5 * (h + h.T)
        self._soft_slack_cols = np.zeros((2, N * 8, ns))                  # + eps in lower rows, - in upper
        cat = np.tile(np.array([0, 0, 0, 1, 1, 1, 2, 2]), N)
        self._soft_slack_cols[0, np.arange(N * 8), M + cat] = 1.0
        self._soft_slack_cols[1, np.arange(N * 8), M + cat] = -1.0
        self._f_slack = np.zeros(nU + ns)
        self._f_slack[nU:] = np.concatenate([np.full(M, self.w.rho_obstacle), np.full(self.N_SOFT, self.w.rho_soft)])
        self._row_layout_cache: dict[int, tuple[F64, NDArray[np.int32], F64, F64]] = {}
        self._soft_margin = np.tile(np.repeat(self.ROW_MARGIN_SOFT, [3, 3, 2]), N)
        # candidate rows of fixed matrix over w: soft lower, soft upper, then the command rows
        n_cmd = len(self._g_cmd)
        self._n_cmd = n_cmd
        cmd_w = np.zeros((n_cmd, nU + ns))
        cmd_w[:, :nU] = self._g_cmd
        self._cmd_w = cmd_w
        self._active_prev_cmd = np.zeros(n_cmd, dtype=bool)
        lo_u, hi_u = self.input_bounds()
        self._dense_bl = np.concatenate([np.tile(lo_u, self.n_moves), np.zeros(ns)])
        self._dense_bu = np.concatenate([np.tile(hi_u, self.n_moves), np.full(ns, DENSE_INF)])
        self.backend.set_hessian(self._h_dense)  # type: ignore[attr-defined]

    def _condense_turn(self, t: F64) -> None:
        """The condensed matrices at the yaw of T = yaw_rotation(psi): the base ones turned
        (states by T, the known terms by T too); the Hessian does not change."""
        N, nz, nx = self.N, self.nz, self.nx
        nU = self.n_moves * self.nu
        self._phi = np.ascontiguousarray((t @ self._phi0 @ t.T).reshape((N + 1) * nz, nz))
        gam = t @ self._gam0                                                # (N+1, nz, nU)
        self._gam = np.ascontiguousarray(gam.reshape((N + 1) * nz, nU))
        self._t_now = t
        self._psim_full: F64 | None = None  # the whole of Psi only when asked (known terms beyond the integrators)
        # the controller's known terms enter the integrators only: a quarter of Psi, which
        # keeps the per-step working set in cache
        t_int = t[nx:, nx:]
        self._psim_int = np.ascontiguousarray(
            ((t @ self._psim0_int).reshape(N + 1, nz, N, 3) @ t_int.T).reshape((N + 1) * nz, N * 3))
        # linear cost: f_v = gq2 dz - 2 T' R ur, with the stage weights and the Riccati matrix
        gq = self._gam.T * self._qbar
        gq[:, N * nz:] = gam[N].T @ self.p_terminal
        self._gq2 = 2.0 * gq
        g8 = gam[1:, 0:8]                                                  # stages 1..N, [p v att]
        g8_flat = g8.reshape(N * 8, nU)
        # soft rows over w = [v, sigma, eps]: lower rows s + eps >= lo, upper rows s - eps <= hi
        self._w_soft_all = np.ascontiguousarray(np.concatenate(
            [np.broadcast_to(g8_flat, (2, N * 8, nU)), self._soft_slack_cols], axis=2).reshape(2 * N * 8, -1))
        self._g_pxy = np.ascontiguousarray(np.concatenate([g8[:, 0], g8[:, 1]]))  # (2N, nU): x, then y
        self._w_fixed = np.ascontiguousarray(np.concatenate([self._w_soft_all, self._cmd_w]))

    def _psim_turned(self) -> F64:
        """Psi at the current yaw, ((N+1) nz, N nz), built when first needed."""
        full = self._psim_full
        if full is None:
            N, nz, t = self.N, self.nz, self._t_now
            psim = (t @ self._psim0.reshape(N + 1, nz, N * nz)).reshape(N + 1, nz, N, nz) @ t.T
            full = self._psim_full = np.ascontiguousarray(psim.reshape((N + 1) * nz, N * nz))
        return full

    def _state_cost(self, z: F64) -> float:
        """z' Qfull z of stacked states (stage weights, the Riccati matrix at the end)."""
        zn = z[self.N * self.nz:]
        return float(self._qbar @ (z * z) + zn @ self.p_terminal @ zn)

    def _row_layout(self, m: int) -> tuple[F64, NDArray[np.int32], F64, F64]:
        """For m active obstacles, per candidate row (obstacle rows, soft lower, soft upper):
        its margin for the first guess, its DAQP sense when warm-started, and buffers for its
        lower and upper bounds with the absent sides already at DAQP's infinity."""
        hit = self._row_layout_cache.get(m)
        if hit is None:
            n8, n_o, n_c = self.N * 8, m * self.N, self._n_cmd
            margin = np.concatenate([np.full(n_o, self.ROW_MARGIN_OBSTACLE_M), self._soft_margin, self._soft_margin,
                                     np.full(n_c, self.ROW_MARGIN_COMMAND)])
            flag = np.concatenate([np.full(n_o + n8, DAQP_LOWER, np.int32), np.full(n8 + n_c, DAQP_UPPER, np.int32)])
            lo = np.full(n_o + 2 * n8 + n_c, -DENSE_INF)
            hi = np.full(n_o + 2 * n8 + n_c, DENSE_INF)
            hi[n_o + 2 * n8:] = self._h_cmd
            hit = self._row_layout_cache[m] = (margin, flag, lo, hi)
        return hit

    def _solve_dense(self) -> QpSolution:
        """Condensed QP over w = [v, sigma, eps] (v: one input per block) with only the rows
        that can bind.

        Candidate rows (obstacle half-spaces, soft lower and upper bounds, per stage) are judged
        on the predicted states, never built in full: the first guess keeps the rows within
        a margin of their bound at the previous solution shifted one stage; after each solve
        any violated row is added and the QP re-solved, so the result is exact. Rows and
        bounds that bound the previous solution start in DAQP's working set.
        """
        N, M, nz, nu, nx = self.N, self.M, self.nz, self.nu, self.nx
        nU = self.n_moves * nu
        nw = nU + M + self.N_SOFT
        z0, zr, ur, c = self._z0, self._zr.ravel(), self._ur.ravel(), self._c
        if self._c_int_only:                                               # states with U = 0
            zfree = self._phi @ z0 + self._psim_int @ c[:, nx:].ravel()
        else:
            zfree = self._phi @ z0 + self._psim_turned() @ c.ravel()
        dz = zfree - zr
        f = self._f_slack.copy()
        f[:nU] = self._gq2 @ dz - self._tr2 @ ur
        zf8 = zfree.reshape(N + 1, nz)[1:, 0:8]                            # (N, 8)
        a_obs, b_obs, active = self._obs
        act = np.flatnonzero(active)
        m = len(act)
        ax, ay = a_obs[act, :, 0], a_obs[act, :, 1]                        # (m, N)
        lo_s, hi_s = self._soft
        # bounds of every candidate row in w (the free response moved to the right side)
        margin, flag, lo_all, hi_all = self._row_layout(m)
        n_obs_rows = m * N
        np.subtract(b_obs[act] - ax * zf8[:, 0], ay * zf8[:, 1], out=lo_all[:n_obs_rows].reshape(m, N))
        np.subtract(lo_s, zf8, out=lo_all[n_obs_rows:n_obs_rows + N * 8].reshape(N, 8))
        np.subtract(hi_s, zf8, out=hi_all[n_obs_rows + N * 8:n_obs_rows + 2 * N * 8].reshape(N, 8))
        fixed_rows, g_pxy = self._w_fixed, self._g_pxy
        # the first input within a tick's rate of the last command; the change penalized
        bl, bu = self._dense_bl.copy(), self._dense_bu.copy()
        bl[:nu], bu[:nu] = self.first_input_bounds()
        if self._u_prev is not None:
            f[:nu] -= 2.0 * self._r_rate * self._u_prev

        def values(w: F64) -> F64:
            """Every candidate row at w: obstacle rows from the predicted positions (their
            matrix is built for the kept rows only), soft rows from their fixed matrix."""
            pxy = g_pxy @ w[:nU]                                          # (2N,): x then y
            v_obs = ax * pxy[:N] + ay * pxy[N:] + w[nU + act][:, None]
            return np.concatenate([v_obs.ravel(), fixed_rows @ w])

        prev = self._w_prev
        w_guess = np.zeros(nw)
        guess = np.zeros(nw, dtype=np.int32)
        if prev is not None:  # the previous plan one stage on, last input held
            u_prev = self._t_blk @ prev[:nU]
            w_guess[:nU] = self._t_avg @ np.concatenate([u_prev[nu:], u_prev[-nu:]])
            w_guess[:nU] = np.clip(w_guess[:nU], bl[:nU], bu[:nU])
            guess[:nU][w_guess[:nU] <= bl[:nU] + 1e-9] = DAQP_LOWER
            guess[:nU][w_guess[:nU] >= bu[:nU] - 1e-9] = DAQP_UPPER
            guess[nU:][prev[nU:] <= 1e-9] = DAQP_LOWER
        else:  # slacks start at zero: the L1 cost would add them one DAQP iteration at a time
            guess[nU:] = DAQP_LOWER
        v = values(w_guess)
        keep = (v - lo_all < margin) | (hi_all - v < margin)
        # rows binding at the previous solution, one stage on
        was = np.zeros(len(v), dtype=bool)
        keys = self._obs_keys
        if self._active_prev_obs:  # only obstacles that had a binding row are kept
            was2 = was[:m * N].reshape(m, N)
            slot_of = {keys[j]: r for r, j in enumerate(act.tolist()) if j < len(keys)}
            for key, hit in self._active_prev_obs.items():
                r = slot_of.get(key)
                if r is not None:
                    was2[r, :-1] = hit[1:]
        was[m * N:m * N + 2 * N * 8] = self._active_prev_soft
        was[m * N + 2 * N * 8:] = self._active_prev_cmd
        total_t, total_it = 0.0, 0
        warm = True
        for _round in range(8):
            idx = np.flatnonzero(keep)
            n_o = int(np.searchsorted(idx, n_obs_rows))
            a_rows = np.empty((len(idx), nw))
            a_rows[n_o:] = fixed_rows[idx[n_o:] - n_obs_rows]
            if n_o:
                r_obs, k_obs = np.divmod(idx[:n_o], N)
                a_rows[:n_o, :nU] = ax[r_obs, k_obs, None] * g_pxy[k_obs] + ay[r_obs, k_obs, None] * g_pxy[N + k_obs]
                a_rows[:n_o, nU:] = 0.0
                a_rows[np.arange(n_o), nU + act[r_obs]] = 1.0             # the obstacle's slack
            sense = np.concatenate([guess, np.where(was[idx], flag[idx], 0)]) if warm else \
                np.zeros(nw + len(idx), dtype=np.int32)
            w, ok, status, iters, tt = self.backend.solve_dense(  # type: ignore[attr-defined]
                f, a_rows, np.concatenate([bu, hi_all[idx]]), np.concatenate([bl, lo_all[idx]]), sense)
            total_t += tt
            total_it += iters
            if not ok or w is None:
                if warm:  # a stale working set can be degenerate: retry cold once
                    warm = False
                    continue
                return QpSolution(None, False, status, total_it, total_t, np.nan)
            v = values(w)
            add = ((v < lo_all - 1e-7) | (v > hi_all + 1e-7)) & ~keep
            if not add.any():
                break
            keep |= add
        else:
            return QpSolution(None, False, "row generation did not converge", total_it, total_t, np.nan)
        self.dense_rows_used = len(idx)
        self._w_prev = w
        tight = keep & ((v - lo_all < 1e-7) | (hi_all - v < 1e-7))
        tight_o = tight[:n_obs_rows].reshape(m, N)
        self._active_prev_obs = {keys[act[r]]: tight_o[r] for r in np.flatnonzero(tight_o.any(axis=1)).tolist()
                                 if act[r] < len(keys)}
        soft_next = np.zeros(2 * N * 8, dtype=bool)        # one stage on: stage k takes k+1's
        t_lo, t_hi = tight[n_obs_rows:n_obs_rows + N * 8], tight[n_obs_rows + N * 8:n_obs_rows + 2 * N * 8]
        soft_next[:N * 8 - 8], soft_next[N * 8:-8] = t_lo[8:], t_hi[8:]
        self._active_prev_soft = soft_next
        self._active_prev_cmd = tight[n_obs_rows + 2 * N * 8:].copy()
        x = np.zeros(self.nvar)
        x[:(N + 1) * nz] = zfree + self._gam @ w[:nU]
        x[self.ou:self.ou + N * nu] = self._t_blk @ w[:nU]
        x[self.os:] = w[nU:]
        # the sparse form's objective (it leaves out the reference's constant cost), when asked
        h = self._h_dense

        def objective() -> float:
            return float(0.5 * w @ (h @ w) + f @ w + self._state_cost(dz) - self._state_cost(zr))

        return QpSolution(x, True, status, total_it, total_t, objective)

    def solve(self, warm_x: F64 | None = None) -> QpSolution:
        if getattr(self.backend, "dense", False):
            self.last_solution = self._solve_dense()
            return self.last_solution
        self._sync_sparse()
        self.backend.update(self._qvec, self._l, self._u,
                            self._A.data if self._dirty_a else None,
                            self._P.data if self._dirty_p else None)
        self._dirty_a = self._dirty_p = False
        self.last_solution = self.backend.solve(warm_x)
        return self.last_solution

    # --- reading a solution --------------------------------------------------------------
    def states(self, x: F64) -> F64:
        return x[:(self.N + 1) * self.nz].reshape(self.N + 1, self.nz)

    def inputs(self, x: F64) -> F64:
        return x[self.ou:self.ou + self.N * self.nu].reshape(self.N, self.nu)

    def obstacle_slacks(self, x: F64) -> F64:
        return x[self.os:self.os + self.M]

    def soft_slacks(self, x: F64) -> F64:
        return x[self.oe:self.oe + self.N_SOFT]
