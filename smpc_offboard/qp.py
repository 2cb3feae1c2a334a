"""The SMPC quadratic program: built once with fixed sparsity, updated in place each step.

Decision vector (sparse form, in a frame centred on the current position):
    z_0..z_N   augmented states [x_k; i_k] (model state and position-error integral)
    u_0..u_{N-1} inputs
    sigma_j    obstacle slacks, one per obstacle slot (its largest violation over the
               horizon), exact L1 penalty plus a small quadratic term (keeps the
               condensed Hessian positive definite)
    eps_c      soft-bound slacks, one per category: position box/floor, velocity, attitude
Constraints: z_0 = measured; z_{k+1} = Az z_k + Bz u_k + c_k; hard input bounds; obstacle
half-spaces a^T p_k + sigma >= b; soft bounds lo - eps <= s_k <= hi + eps; slacks >= 0.

The solver sits behind `QpBackend` (OSQP by default; Clarabel for tests and benchmarks).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg import solve_discrete_are

from .model import PredictionModel

F64 = NDArray[np.float64]
INF = np.inf


@dataclass(frozen=True)
class QpSolution:
    x: F64 | None
    ok: bool
    status: str
    iterations: int
    solve_time_s: float
    objective: float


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


class DaqpBackend:
    """Dual active-set (DAQP) on the condensed QP: inputs and slacks only."""

    name = "daqp"
    dense = True

    def __init__(self, primal_tol: float = 1e-6, iter_limit: int = 2000) -> None:
        import daqp

        self._daqp = daqp
        self.primal_tol, self.iter_limit = primal_tol, iter_limit

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None:
        pass  # the condensed problem is rebuilt by SmpcQp each step

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None:
        pass

    def solve(self, warm_x: F64 | None) -> QpSolution:  # the sparse path is never used
        raise NotImplementedError("DaqpBackend solves condensed problems: SmpcQp.solve() calls solve_dense")

    def solve_dense(self, h: F64, f: F64, a: F64, bu: F64, bl: F64) -> tuple[F64 | None, bool, str, int, float]:
        x, _fval, flag, info = self._daqp.solve(h, f, a, bu, bl, None, primal_tol=self.primal_tol,
                                                iter_limit=self.iter_limit)
        ok = flag in (1, 2) and x is not None and bool(np.all(np.isfinite(x)))
        names = {1: "solved", 2: "solved soft", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
                 -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial set"}
        return (np.asarray(x) if ok else None, ok, names.get(int(flag), f"daqp {flag}"),
                int(info.get("iterations", 0)), float(info.get("solve_time", 0.0)))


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
    rho_obstacle: float = 2000.0
    rho_soft: float = 500.0
    slack_quadratic: float = 1.0


@dataclass(frozen=True)
class QpBounds:
    max_tilt_rad: float = 0.45
    acc_z_range_m_s2: tuple[float, float] = (-7.0, 7.0)
    max_moment_n_m: tuple[float, float, float] = (1.5, 1.5, 0.3)
    max_vel_m_s: tuple[float, float] = (6.0, 3.0)  # horizontal per axis, vertical
    max_rate_rad_s: float = 3.0


class SmpcQp:
    """The QP of one SMPC configuration; `stage` methods set the per-step values."""

    N_SOFT = 3  # position, velocity, attitude slack per stage

    def __init__(self, model: PredictionModel, n_stages: int, dt_s: float, max_obstacles: int,
                 weights: QpWeights, bounds: QpBounds, backend: QpBackend) -> None:
        self.model, self.N, self.dt, self.M = model, n_stages, dt_s, max_obstacles
        self.w, self.bounds, self.backend = weights, bounds, backend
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
        self._build()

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
        for k in range(N):
            tp.add(self.ui(k, np.arange(nu)), self.ui(k, np.arange(nu)), 2.0 * rd)
        ns = M + self.N_SOFT
        tp.add(self.os + np.arange(ns), self.os + np.arange(ns), 2.0 * self.w.slack_quadratic)
        pr, pc, pv = tp.arrays()
        self.P, self._p_pos = _csc_with_slots(pr, pc, pv, (self.nvar, self.nvar))
        self.qvec = np.zeros(self.nvar)
        self.qvec[self.os:self.os + M] = self.w.rho_obstacle
        self.qvec[self.oe:] = self.w.rho_soft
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
        self.nrow = row
        ar, ac, av = ta.arrays()
        self.A, self._a_pos = _csc_with_slots(ar, ac, av, (row, self.nvar))
        self.l = np.full(row, -INF)
        self.u = np.full(row, INF)
        self.l[self.r_sig:self.r_soft] = 0.0
        self.l[self.r_eps:] = 0.0
        # hard input bounds
        lo_u, hi_u = self.input_bounds()
        self.l[self.r_u:self.r_u + N * nu] = np.tile(lo_u, N)
        self.u[self.r_u:self.r_u + N * nu] = np.tile(hi_u, N)
        self._obs = (np.zeros((M, N, 2)), np.zeros((M, N)), np.zeros(M, dtype=bool))
        self._z0 = np.zeros(nz)
        self._c = np.zeros((N, nz))
        self._zr, self._ur = np.zeros((N + 1, nz)), np.zeros((N, nu))
        self._soft = (np.full((N, 8), -INF), np.full((N, 8), INF))
        self.set_yaw(0.0)
        self.backend.setup(self.P, self.qvec, self.A, self.l, self.u)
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
        az, bz = self.augmented(psi)
        azv = -az[self._az_pat]
        bzv = -bz[self._bz_pat]
        for s in self._az_slots:
            self.A.data[self._a_pos[s]] = azv
        for s in self._bz_slots:
            self.A.data[self._a_pos[s]] = bzv
        pt = self.terminal_cost(psi)
        self.P.data[self._p_pos[self._p_term_slots]] = 2.0 * pt[self._p_term_iu]
        self.p_terminal = pt
        self._dirty_a = self._dirty_p = True
        if getattr(self.backend, "dense", False):
            self._condense_matrices(az, bz)

    def set_obstacles(self, a: F64, b: F64, active: NDArray[np.bool_]) -> None:
        """a: (M, N, 2) normals, b: (M, N) offsets in the QP frame, active: (M,)."""
        self._obs = (a, b, active)
        self.A.data[self._a_pos[self._obs_x]] = np.where(active[:, None], a[..., 0], 0.0)
        self.A.data[self._a_pos[self._obs_y]] = np.where(active[:, None], a[..., 1], 0.0)
        lo = np.where(active[:, None], b, -INF)
        self.l[self.r_obs:self.r_obs + self.M * self.N] = lo.ravel()
        self._dirty_a = True

    def set_initial(self, z0: F64) -> None:
        self._z0 = np.asarray(z0, float).copy()
        self.l[:self.nz] = z0
        self.u[:self.nz] = z0

    def set_affine(self, c: F64) -> None:
        """c: (N, nz), the known terms of the dynamics (the reference in the integrator)."""
        r = slice(self.r_dyn, self.r_dyn + self.N * self.nz)
        self._c = np.asarray(c, float).copy()
        self.l[r] = c.ravel()
        self.u[r] = c.ravel()

    def set_reference(self, z_ref: F64, u_ref: F64) -> None:
        """z_ref: (N+1, nz), u_ref: (N, nu) in the QP frame."""
        nz, nu, N = self.nz, self.nu, self.N
        q = self.qvec
        q[:N * nz] = (-2.0 * self._qd * z_ref[:N]).ravel()
        q[N * nz:(N + 1) * nz] = -2.0 * self.p_terminal @ z_ref[N]
        q[self.ou:self.ou + N * nu] = (-2.0 * self._rd * u_ref).ravel()
        self._zr, self._ur = z_ref, u_ref

    def constant_cost(self) -> float:
        zr, ur, N = self._zr, self._ur, self.N
        return float(np.sum(self._qd * zr[:N] ** 2) + zr[N] @ self.p_terminal @ zr[N]
                     + np.sum(self._rd * ur ** 2))

    def set_soft_bounds(self, lo: F64, hi: F64) -> None:
        """lo, hi: (N, 8) bounds on [p(3), v(3), att(2)] per stage k = 1..N (QP frame)."""
        self._soft = (np.asarray(lo, float).copy(), np.asarray(hi, float).copy())
        if not hasattr(self, "_soft_lo_idx"):
            lo_i: list[int] = []
            hi_i: list[int] = []
            for row, n in self._soft_rows:
                lo_i.extend(range(row, row + n))
                hi_i.extend(range(row + n, row + 2 * n))
            self._soft_lo_idx, self._soft_hi_idx = np.array(lo_i), np.array(hi_i)
        self.l[self._soft_lo_idx] = np.asarray(lo).ravel()
        self.u[self._soft_hi_idx] = np.asarray(hi).ravel()

    # --- condensed form (dense backends) ------------------------------------------------
    def _condense_matrices(self, az: F64, bz: F64) -> None:
        """Z = Phi z0 + Gamma U + Psi C for the stacked states Z = [z_0..z_N] (per yaw)."""
        N, nz, nu = self.N, self.nz, self.nu
        pw = [np.eye(nz)]
        for _ in range(N):
            pw.append(az @ pw[-1])
        phi = np.stack(pw)                                 # (N+1, nz, nz)
        gam = np.zeros((N + 1, nz, N, nu))
        psi = np.zeros((N + 1, nz, N, nz))
        for k in range(1, N + 1):
            for j in range(k):
                gam[k, :, j, :] = pw[k - 1 - j] @ bz
                psi[k, :, j, :] = pw[k - 1 - j]
        self._phi = phi.reshape((N + 1) * nz, nz)
        self._gam = gam.reshape((N + 1) * nz, N * nu)
        self._psim = psi.reshape((N + 1) * nz, N * nz)
        qbar = np.concatenate([np.tile(self._qd, N), np.zeros(nz)])
        self._qbar, self._rbar = qbar, np.tile(self._rd, N)
        gq = self._gam.T * qbar
        pn = self.p_terminal
        g_n = self._gam[N * nz:]
        self._h_uu = 2.0 * (gq @ self._gam + g_n.T @ pn @ g_n + np.diag(np.tile(self._rd, N)))
        g3 = gam[1:]                                       # stages 1..N
        self._g_pos = g3[:, 0:2].reshape(N, 2, N * nu)
        self._g_soft = g3[:, 0:8].reshape(N, 8, N * nu)

    def _dense_rows(self, zf: F64) -> tuple[F64, F64, F64]:
        """Every inequality row of the condensed QP: (A, lower, upper) over [U, sigma, eps]."""
        N, M = self.N, self.M
        nU = N * self.nu
        n = nU + M + self.N_SOFT
        a, b, active = self._obs
        blocks, los, his = [], [], []
        act = np.nonzero(active)[0]
        if len(act):
            coef = np.einsum("mki,kin->mkn", a[act], self._g_pos)        # (m, N, nU)
            blk = np.zeros((len(act), N, n))
            blk[:, :, :nU] = coef
            blk[np.arange(len(act)), :, nU + act] = 1.0
            blocks.append(blk.reshape(-1, n))
            los.append((b[act] - np.einsum("mki,ki->mk", a[act], zf[:, 0:2])).ravel())
            his.append(np.full(len(act) * N, 1e30))
        lo, hi = self._soft
        g = self._g_soft.transpose(1, 0, 2)                                # (8, N, nU)
        cat = np.array([0, 0, 0, 1, 1, 1, 2, 2])
        for sign, bound in ((1.0, lo), (-1.0, hi)):
            blk = np.zeros((8, N, n))
            blk[:, :, :nU] = g
            blk[np.arange(8), :, nU + M + cat] = sign
            blocks.append(blk.reshape(-1, n))
            rhs = (bound - zf[:, 0:8]).T.ravel()
            los.append(rhs if sign > 0 else np.full(8 * N, -1e30))
            his.append(np.full(8 * N, 1e30) if sign > 0 else rhs)
        return np.vstack(blocks), np.concatenate(los), np.concatenate(his)

    def _row_margins(self, n_rows: int) -> F64:
        """How close to its bound a row must be to start in the active-set guess, in its own
        units: 1 m for obstacle and position rows, 0.5 m/s for velocity, 0.1 rad for tilt."""
        N = self.N
        per_comp = np.array([1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.1, 0.1])
        soft = np.tile(np.repeat(per_comp, N), 2)
        n_obs = n_rows - len(soft)
        return np.concatenate([np.full(n_obs, 1.0), soft])

    def _solve_dense(self) -> QpSolution:
        """Condensed QP with only the rows that can bind: rows out of reach within the horizon
        are left out, then every row is checked and violated ones are added back (exact)."""
        N, M, nz, nu = self.N, self.M, self.nz, self.nu
        nU, ns = N * nu, M + self.N_SOFT
        n = nU + ns
        z0, zr, ur = self._z0, self._zr, self._ur
        zfree = self._phi @ z0 + self._psim @ self._c.ravel()          # states with U = 0
        dz = zfree - zr.ravel()
        f_u = 2.0 * (self._gam.T @ (self._qbar * dz)) + 2.0 * (self._gam[N * nz:].T @ (self.p_terminal @ dz[N * nz:]))
        f_u -= 2.0 * (self._rbar * ur.ravel())
        h = np.zeros((n, n))
        h[:nU, :nU] = self._h_uu
        h[nU:, nU:] = 2.0 * self.w.slack_quadratic * np.eye(ns)
        f = np.concatenate([f_u, np.full(M, self.w.rho_obstacle), np.full(self.N_SOFT, self.w.rho_soft)])
        zf = zfree.reshape(N + 1, nz)[1:]
        a_all, lo_all, hi_all = self._dense_rows(zf)
        # start from the rows nearly active at the previous solution shifted one stage (or at
        # U = 0), then add back any row the solution violates: exact, usually one round
        w_guess = np.zeros(n)
        prev = getattr(self, "_w_prev", None)
        if prev is not None and len(prev) == n:
            w_guess[:nU - nu], w_guess[nU - nu:nU] = prev[nu:nU], prev[nU - nu:nU]
        v0 = a_all @ w_guess
        margin = self._row_margins(len(lo_all))
        keep = (v0 - lo_all < margin) | (hi_all - v0 < margin)
        lo_u, hi_u = self.input_bounds()
        bl0 = np.concatenate([np.tile(lo_u, N), np.zeros(ns)])
        bu0 = np.concatenate([np.tile(hi_u, N), np.full(ns, 1e30)])
        total_t, total_it = 0.0, 0
        for _round in range(4):
            idx = np.nonzero(keep)[0]
            w, ok, status, iters, tt = self.backend.solve_dense(  # type: ignore[attr-defined]
                h, f, a_all[idx], np.concatenate([bu0, hi_all[idx]]), np.concatenate([bl0, lo_all[idx]]))
            total_t += tt
            total_it += iters
            if not ok or w is None:
                return QpSolution(None, False, status, total_it, total_t, np.nan)
            v = a_all @ w
            viol = ((v < lo_all - 1e-7) | (v > hi_all + 1e-7)) & ~keep
            if not np.any(viol):
                break
            keep |= viol
        self.dense_rows_used = int(keep.sum())
        self._w_prev = w.copy()
        x = np.zeros(self.nvar)
        x[:(N + 1) * nz] = zfree + self._gam @ w[:nU]
        x[self.ou:self.ou + nU] = w[:nU]
        x[self.os:self.os + ns] = w[nU:]
        obj = float(0.5 * x @ (self.P @ x + self.P.T @ x - self.P.diagonal() * x) + self.qvec @ x)
        return QpSolution(x, True, status, total_it, total_t, obj)

    def solve(self, warm_x: F64 | None = None) -> QpSolution:
        if getattr(self.backend, "dense", False):
            return self._solve_dense()
        self.backend.update(self.qvec, self.l, self.u,
                            self.A.data if self._dirty_a else None,
                            self.P.data if self._dirty_p else None)
        self._dirty_a = self._dirty_p = False
        return self.backend.solve(warm_x)

    # --- reading a solution --------------------------------------------------------------
    def states(self, x: F64) -> F64:
        return x[:(self.N + 1) * self.nz].reshape(self.N + 1, self.nz)

    def inputs(self, x: F64) -> F64:
        return x[self.ou:self.ou + self.N * self.nu].reshape(self.N, self.nu)

    def obstacle_slacks(self, x: F64) -> F64:
        return x[self.os:self.os + self.M]

    def soft_slacks(self, x: F64) -> F64:
        return x[self.oe:self.oe + self.N_SOFT]
