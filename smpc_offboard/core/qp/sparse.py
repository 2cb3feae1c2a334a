"""The sparse form of the SMPC's QP: states, inputs and slacks all decision variables,
set up once with fixed sparsity (osqp-python's way), then only values updated.

    minimize 1/2 x'Px + q'x  s.t.  l <= Ax <= u,  x as in QpLayout

OSQP solves it (the default beyond the condensed form's size); Clarabel is the reference
of the tests and benchmarks.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from smpc_offboard.core.qp.problem import F64, INF, QpForm, QpSolution, SmpcProblem


class SparseBackend(Protocol):
    """The wire to a sparse QP solver: minimize 1/2 x'Px + q'x s.t. l <= Ax <= u, set up once,
    values updated in place (a_data, p_data: the matrices' data in their fixed pattern)."""

    name: str

    def setup(self, p: sp.csc_matrix, q: F64, a: sp.csc_matrix, l: F64, u: F64) -> None: ...

    def update(self, q: F64, l: F64, u: F64, a_data: F64 | None, p_data: F64 | None) -> None: ...

    def solve(self) -> QpSolution: ...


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
        if self.solver is None:
            raise RuntimeError("setup() first")
        self.solver.update(**kw)

    def solve(self) -> QpSolution:
        """OSQP warm-starts from its previous solution by itself (warm_starting)."""
        s = self.solver
        if s is None:
            raise RuntimeError("setup() first")
        r = s.solve(raise_error=False)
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
        if p_data is not None and self.p is not None:
            self.p.data[:] = p_data

    def solve(self) -> QpSolution:
        import clarabel

        if self.p is None:
            raise RuntimeError("setup() first")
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
    """Entries of a sparse matrix as they are added; add() returns their numbers (slots)."""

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


class SparseQp(QpForm):
    """The sparse form, behind a SparseBackend. Its vectors are written when solved or read
    (`A`, `P`, `l`, `u`, `q`), from the per-step values that changed since."""

    def __init__(self, problem: SmpcProblem, backend: SparseBackend) -> None:
        super().__init__(problem)
        self.backend = backend
        self._stale: set[str] = set()
        self._build()
        self.set_yaw(0.0)
        self._sync()
        backend.setup(self._p, self._q, self._a, self._l, self._u)
        self._dirty_a = self._dirty_p = False

    @property
    def n_rows(self) -> int:
        return self._a.shape[0]

    def _build(self) -> None:
        pr = self.problem
        lay, nz, nu = pr.layout, pr.nz, pr.nu
        # pattern of Az/Bz over yaw
        probes = [pr.augmented(p) for p in (0.0, 0.7, 2.3)]
        self._az_pat = np.any([np.abs(a) > 1e-15 for a, _ in probes], axis=0)
        self._bz_pat = np.any([np.abs(b) > 1e-15 for _, b in probes], axis=0)
        self._build_cost(np.arange(nz), np.arange(nu))
        # constraints, block by block; self.rows names each block's first row
        ta = _Triplets()
        rows: dict[str, int] = {}
        row = self._model_rows(ta, rows, 0)
        row = self._obstacle_rows(ta, rows, row)
        row = self._bound_rows(ta, rows, row)
        self.rows = rows
        self._a, self._a_pos = _csc_with_slots(*ta.arrays(), (row, lay.n_var))
        self._l = np.full(row, -INF)
        self._u = np.full(row, INF)
        self._l[rows["slacks"]:rows["soft"]] = 0.0
        self._l[rows["blocks"]:rows["obstacles"]] = 0.0
        self._u[rows["blocks"]:rows["obstacles"]] = 0.0
        self._u[rows["speed"]:rows["commands"]] = pr.speed_h
        self._u[rows["commands"]:] = pr.command_h
        lo_u, hi_u = pr.input_bounds()
        n_in = pr.n_stages * nu
        self._l[rows["inputs"]:rows["inputs"] + n_in] = np.tile(lo_u, pr.n_stages)
        self._u[rows["inputs"]:rows["inputs"] + n_in] = np.tile(hi_u, pr.n_stages)
        self._stale.update({"obstacles", "initial", "affine", "reference", "previous", "soft"})

    def _build_cost(self, all_z: NDArray[np.int64], all_u: NDArray[np.int64]) -> None:
        """P = 2 blockdiag(Q, ..., Q, P_N; R, ...), upper triangle, and the slacks' linear cost."""
        pr = self.problem
        lay, N, nz, w = pr.layout, pr.n_stages, pr.nz, pr.weights
        tp = _Triplets()
        for k in range(N):
            tp.add(lay.z(k, all_z), lay.z(k, all_z), 2.0 * pr.q_stage)
        iu = np.triu_indices(nz)
        self._p_terminal_slots = tp.add(lay.z(N, iu[0]), lay.z(N, iu[1]), 0.0)
        self._p_terminal_iu = iu
        # input cost, and the change between stages sum_k (u_k - u_{k-1})' Rd (u_k - u_{k-1}),
        # u_{-1} the last command (its linear part is set with it)
        rr = pr.r_rate
        for k in range(N):
            n_terms = (1.0 if k < N - 1 else 0.0) + 1.0
            tp.add(lay.u(k, all_u), lay.u(k, all_u), 2.0 * (pr.r_stage + n_terms * rr))
        if rr.any():
            for k in range(1, N):
                tp.add(lay.u(k - 1, all_u), lay.u(k, all_u), -2.0 * rr)
        n_slack = pr.max_obstacles + lay.n_soft_groups
        tp.add(lay.sigma0 + np.arange(n_slack), lay.sigma0 + np.arange(n_slack), 2.0 * w.slack_quadratic)
        self._p, self._p_pos = _csc_with_slots(*tp.arrays(), (lay.n_var, lay.n_var))
        self._q = np.zeros(lay.n_var)
        self._q[lay.sigma0:lay.eps0] = w.rho_obstacle
        self._q[lay.eps0:] = w.rho_soft

    def _model_rows(self, ta: _Triplets, rows: dict[str, int], row: int) -> int:
        """z_0 = measured; z_{k+1} - Az z_k - Bz u_k = c_k; the input bounds; u_k = u_{k-1} in a block."""
        pr = self.problem
        lay, N, nz, nu = pr.layout, pr.n_stages, pr.nz, pr.nu
        all_z, all_u = np.arange(nz), np.arange(nu)
        az_r, az_c = np.nonzero(self._az_pat)
        bz_r, bz_c = np.nonzero(self._bz_pat)
        rows["initial"] = row
        ta.add(row + all_z, lay.z(0, all_z), 1.0)
        row += nz
        rows["dynamics"] = row
        self._az_slots, self._bz_slots = [], []
        for k in range(N):
            r0 = row + k * nz
            ta.add(r0 + all_z, lay.z(k + 1, all_z), 1.0)
            # -Az z_k: diagonal of Az shares no slot with +I of z_{k+1} (different columns)
            self._az_slots.append(ta.add(r0 + az_r, lay.z(k, az_c), 0.0))
            self._bz_slots.append(ta.add(r0 + bz_r, lay.u(k, bz_c), 0.0))
        row += N * nz
        rows["inputs"] = row
        for k in range(N):
            ta.add(row + k * nu + all_u, lay.u(k, all_u), 1.0)
        row += N * nu
        rows["blocks"] = row
        for k in (np.flatnonzero(np.diff(pr.block_of_stage) == 0) + 1).tolist():
            ta.add(row + all_u, lay.u(k, all_u), 1.0)
            ta.add(row + all_u, lay.u(k - 1, all_u), -1.0)
            row += nu
        return row

    def _obstacle_rows(self, ta: _Triplets, rows: dict[str, int], row: int) -> int:
        """a_x x_k + a_y y_k + sigma_j >= b, k = 1..N (values set each step); sigma, eps >= 0."""
        pr = self.problem
        lay, N, M = pr.layout, pr.n_stages, pr.max_obstacles
        rows["obstacles"] = row
        obs_x, obs_y = np.zeros((M, N), np.int64), np.zeros((M, N), np.int64)
        px, py = lay.states.pos.start, lay.states.pos.start + 1
        for j in range(M):
            for k in range(N):
                r = row + j * N + k
                obs_x[j, k] = ta.add(r, lay.z(k + 1, px), 0.0)[0]
                obs_y[j, k] = ta.add(r, lay.z(k + 1, py), 0.0)[0]
                ta.add(r, lay.sigma0 + j, 1.0)
        self._obs_x, self._obs_y = obs_x, obs_y
        row += M * N
        rows["slacks"] = row
        n_slack = M + lay.n_soft_groups
        ta.add(row + np.arange(n_slack), lay.sigma0 + np.arange(n_slack), 1.0)
        return row + n_slack

    def _bound_rows(self, ta: _Triplets, rows: dict[str, int], row: int) -> int:
        """The soft bounds lo <= s + eps, s - eps <= hi; the speed polygon n' v_xy - eps_vel <= h;
        the command rows G v <= h on each block's first stage."""
        pr = self.problem
        lay, N, nu = pr.layout, pr.n_stages, pr.nu
        rows["soft"] = row
        soft_lo_rows, soft_hi_rows = [], []
        for k in range(N):
            for g, group in enumerate(lay.soft):
                idx = np.arange(group.states.start, group.states.stop)
                n = len(idx)
                e = lay.eps0 + g
                ta.add(row + np.arange(n), lay.z(k + 1, idx), 1.0)
                ta.add(row + np.arange(n), np.full(n, e), 1.0)
                ta.add(row + n + np.arange(n), lay.z(k + 1, idx), 1.0)
                ta.add(row + n + np.arange(n), np.full(n, e), -1.0)
                soft_lo_rows.append(row + np.arange(n))
                soft_hi_rows.append(row + n + np.arange(n))
                row += 2 * n
        self._soft_lo_rows, self._soft_hi_rows = np.concatenate(soft_lo_rows), np.concatenate(soft_hi_rows)
        rows["speed"] = row
        vx = lay.states.vel.start
        e_vel = lay.eps0 + lay.soft_group_index("velocity")
        for k in range(N):
            for n in pr.speed_normals:
                ta.add(np.full(2, row), lay.z(k + 1, np.array([vx, vx + 1])), n)
                ta.add(row, e_vel, -1.0)
                row += 1
        rows["commands"] = row
        for i, g in enumerate(pr.command_g):
            cols = np.flatnonzero(g)
            blk, inp = np.divmod(cols, nu)
            ta.add(np.full(len(cols), row + i), lay.u0 + pr.block_start[blk] * nu + inp, g[cols])
        return row + len(pr.command_g)

    def _changed(self, what: str) -> None:
        self._stale.add(what)

    def _turned(self, t: F64) -> None:
        pr = self.problem
        az, bz = t @ pr.az0 @ t.T, t @ pr.bz0
        azv, bzv = -az[self._az_pat], -bz[self._bz_pat]
        for s in self._az_slots:
            self._a.data[self._a_pos[s]] = azv
        for s in self._bz_slots:
            self._a.data[self._a_pos[s]] = bzv
        self._p.data[self._p_pos[self._p_terminal_slots]] = 2.0 * self.p_terminal[self._p_terminal_iu]
        self._stale.add("reference")  # its terminal part uses the Riccati matrix
        self._dirty_a = self._dirty_p = True

    # --- the matrices and vectors, current ----------------------------------------------------
    @property
    def A(self) -> sp.csc_matrix:
        self._sync()
        return self._a

    @property
    def P(self) -> sp.csc_matrix:
        self._sync()
        return self._p

    @property
    def l(self) -> F64:  # noqa: E743 (OSQP's name)
        self._sync()
        return self._l

    @property
    def u(self) -> F64:
        self._sync()
        return self._u

    @property
    def q(self) -> F64:
        self._sync()
        return self._q

    def _sync(self) -> None:
        stale = self._stale
        if not stale:
            return
        pr, rows = self.problem, self.rows
        N, nz, nu, M = pr.n_stages, pr.nz, pr.nu, pr.max_obstacles
        a_mat, l, u = self._a, self._l, self._u
        if "obstacles" in stale:
            a, b, active = self.obstacle_a, self.obstacle_b, self.obstacle_active
            a_mat.data[self._a_pos[self._obs_x]] = np.where(active[:, None], a[..., 0], 0.0)
            a_mat.data[self._a_pos[self._obs_y]] = np.where(active[:, None], a[..., 1], 0.0)
            r = rows["obstacles"]
            l[r:r + M * N] = np.where(active[:, None], b, -INF).ravel()
            self._dirty_a = True
        if "initial" in stale:
            l[:nz] = u[:nz] = self.z0
        if "affine" in stale:
            dyn = slice(rows["dynamics"], rows["dynamics"] + N * nz)
            l[dyn] = u[dyn] = self.known_terms.ravel()
        if "reference" in stale:
            q, lay = self._q, self.layout
            q[:N * nz] = (-2.0 * pr.q_stage * self.z_ref[:N]).ravel()
            q[N * nz:(N + 1) * nz] = -2.0 * self.p_terminal @ self.z_ref[N]
            q[lay.u0:lay.sigma0] = (-2.0 * pr.r_stage * self.u_ref).ravel()
            if self.u_prev is not None:
                q[lay.u0:lay.u0 + nu] -= 2.0 * pr.r_rate * self.u_prev
        if "previous" in stale:
            r = rows["inputs"]
            l[r:r + nu], u[r:r + nu] = self.first_input_bounds()
        if "soft" in stale:
            l[self._soft_lo_rows] = self.soft_lo.ravel()
            u[self._soft_hi_rows] = self.soft_hi.ravel()
        stale.clear()

    def solve(self) -> QpSolution:
        self._sync()
        self.backend.update(self._q, self._l, self._u,
                            self._a.data if self._dirty_a else None,
                            self._p.data if self._dirty_p else None)
        self._dirty_a = self._dirty_p = False
        self.last_solution = self.backend.solve()
        return self.last_solution
