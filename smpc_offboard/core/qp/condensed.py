"""The condensed form of the SMPC's QP: the states eliminated, the decision vector
w = [v, sigma, eps] with v one input per move block, solved by a dense dual active-set
solver (DAQP) on only the rows that can bind.

    Z = Phi z_0 + Gamma v + Psi C           (stacked states, C the known terms)
    minimize 1/2 w'Hw + f'w  s.t.  bl <= [w; A_rows w] <= bu

The Hessian H is the same at every yaw and every step (it is factored once); Phi, Gamma and
Psi are built once at yaw 0 and turned. Every candidate row (obstacle half-spaces, soft
lower and upper bounds per stage, command rows) is judged on the predicted states, never
built in full: see CondensedQp.solve.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.core.qp import kernels
from smpc_offboard.core.qp.kernels import DAQP_LOWER, DAQP_UPPER  # DAQP's sense flags of an active lower / upper bound
from smpc_offboard.core.qp.problem import F64, QpForm, QpSolution, SmpcProblem

DAQP_STATUS = {1: "solved", 2: "solved soft", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial set"}
DENSE_INF = 1e30  # DAQP's infinity


class DenseResult(NamedTuple):
    w: F64 | None
    ok: bool
    status: str
    iterations: int
    solve_time_s: float


@runtime_checkable
class DenseBackend(Protocol):
    """The wire to a dense QP solver with a fixed Hessian:
    min 1/2 w'Hw + f'w s.t. bl <= [w; a w] <= bu (the first len(w) bounds are simple)."""

    name: str

    def set_hessian(self, h: F64) -> None: ...

    def solve_dense(self, f: F64, a: F64, bu: F64, bl: F64,
                    active_guess: NDArray[np.int32] | None = None) -> DenseResult: ...


class DaqpBackend:
    """Dual active-set (DAQP) on the condensed QP: inputs and slacks only.

    The condensed Hessian is fixed (it does not even change with the yaw), so DAQP's
    workspaces are kept and only the rows, bounds and linear cost are updated: its Cholesky
    factor is computed once per workspace, and again only if set_hessian() is called. A
    workspace has a fixed row count, so there is one per power of two (8, 16, 32, ...) and a
    problem's rows are padded with free rows up to its size.
    """

    name = "daqp"

    def __init__(self, primal_tol: float = 1e-6, iter_limit: int = 2000) -> None:
        import daqp

        self._daqp = daqp
        self.primal_tol, self.iter_limit = primal_tol, iter_limit
        self._h: F64 | None = None
        self._h_version = 0
        self._slots: dict[int, _DaqpSlot] = {}

    def set_hessian(self, h: F64) -> None:
        self._h = np.ascontiguousarray(h, dtype=np.float64)
        self._h_version += 1

    def solve_dense(self, f: F64, a: F64, bu: F64, bl: F64,
                    active_guess: NDArray[np.int32] | None = None) -> DenseResult:
        """active_guess: per bound (simple ones first, then the rows), 0 free, DAQP_UPPER or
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
                return DenseResult(None, False, f"daqp setup {flag}", 0, 0.0)
        elif slot.h_version != self._h_version:
            slot.model.update(H=h, f=f, A=slot.a, bupper=slot.bu, blower=slot.bl, sense=slot.sense)
        else:
            slot.model.update(f=f, A=slot.a, bupper=slot.bu, blower=slot.bl, sense=slot.sense)
        slot.h_version = self._h_version
        x, _fval, flag, info = slot.model.solve()
        ok = flag in (1, 2) and x is not None and math.isfinite(float(np.dot(x, x)))  # NaN and inf spread
        return DenseResult(np.array(x) if ok else None, ok, DAQP_STATUS.get(int(flag), f"daqp {flag}"),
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


class CondensedQp(QpForm):
    """The condensed form behind a DenseBackend; its solutions are given in the sparse form's
    decision vector (states, inputs per stage, slacks), so that readers see one layout."""

    ROW_MARGIN_OBSTACLE_M = 0.3   # first guess: obstacle rows this near their bound
    ROW_MARGIN_COMMAND = 0.05     # command rows (rad, m/s^2)
    MAX_ROUNDS = 8                # row generation: solve, add the violated rows, solve again

    def __init__(self, problem: SmpcProblem, backend: DenseBackend) -> None:
        super().__init__(problem)
        self.backend = backend
        lay, N = problem.layout, problem.n_stages
        soft = lay.soft_states
        # the soft-bounded states as a slice when they are contiguous (a view, not a copy)
        self._soft_cols: slice | NDArray[np.int64] = (
            slice(int(soft[0]), int(soft[-1]) + 1) if np.array_equal(soft, np.arange(soft[0], soft[-1] + 1)) else soft)
        self._soft_idx = np.asarray(soft, dtype=np.int64)            # the same, for the kernels
        self._n_soft_rows = N * lay.n_soft                          # per side (lower, upper)
        self._no_input, self._no_w = np.zeros(problem.nu), np.zeros(0)  # the kernels' "none"
        self._w_prev: F64 | None = None
        self._active_prev_obs: dict[Any, NDArray[np.bool_]] = {}
        self._active_prev_soft = np.zeros(2 * self._n_soft_rows, dtype=bool)
        self._active_prev_cmd = np.zeros(len(problem.command_g), dtype=bool)
        self._n_speed_rows = N * len(problem.speed_normals)         # the horizontal speed polygon
        self._active_prev_speed = np.zeros(self._n_speed_rows, dtype=bool)
        self.rows_used = 0
        self._condense()
        self.set_yaw(0.0)

    @property
    def hessian(self) -> F64:
        """H of the condensed QP (the same at every yaw)."""
        return self._h

    def prediction(self, z0: F64, v: F64) -> F64:
        """Stacked states (N+1, nz) from z0 and the block inputs v, without known terms."""
        N, nz = self.problem.n_stages, self.problem.nz
        return (self._phi @ z0 + self._gam @ v).reshape(N + 1, nz)

    def _condense(self) -> None:
        """Once, at yaw 0: Z = Phi z0 + Gamma v + Psi C, the Hessian (the same at every yaw)
        and its factorization in the backend."""
        pr, lay = self.problem, self.layout
        az, bz = pr.az0, pr.bz0
        N, nz, nu, M, nx = pr.n_stages, pr.nz, pr.nu, pr.max_obstacles, pr.nx
        n_v, n_slack = pr.n_moves * nu, M + lay.n_soft_groups   # decision inputs: one per block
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
        t_blk = np.kron(np.eye(pr.n_moves)[pr.block_of_stage], np.eye(nu))  # (N nu, n_v)
        self._t_blk = t_blk
        self._t_avg = np.linalg.solve(t_blk.T @ t_blk, t_blk.T)            # v of the nearest U
        self._phi0 = pw                                                    # (N+1, nz, nz)
        self._gam0 = (gam.transpose(0, 2, 1, 3).reshape((N + 1) * nz, N * nu) @ t_blk).reshape(N + 1, nz, n_v)
        self._psi0 = psi.transpose(0, 2, 1, 3).reshape((N + 1) * nz, N, nz)
        # integrator part, laid out for turning: (N+1, nz, N*3) from the left, (..., 3) from the right
        self._psi0_int = np.ascontiguousarray(
            psi[:, :, :, nx:].transpose(0, 2, 1, 3).reshape(N + 1, nz, N, 3)).reshape(N + 1, nz, N * 3)
        self._q_bar = np.concatenate([np.tile(pr.q_stage, N), np.zeros(nz)])
        r_bar = np.tile(pr.r_stage, N)
        self._r_lin = 2.0 * t_blk.T * r_bar                               # (n_v, N nu): f_v's -2 T' R u_ref
        g0 = self._gam0.reshape((N + 1) * nz, n_v)
        h = np.zeros((n_v + n_slack, n_v + n_slack))
        h[:n_v, :n_v] = (2.0 * ((g0.T * self._q_bar) @ g0 + self._gam0[N].T @ pr.p_terminal0 @ self._gam0[N])
                         + self._r_lin @ t_blk)
        # the change between inputs: v_0 - u_prev, then v_j - v_{j-1} (inside a block it is 0)
        d1 = np.eye(pr.n_moves) - np.eye(pr.n_moves, k=-1)
        dk = np.kron(d1, np.eye(nu))
        h[:n_v, :n_v] += 2.0 * (dk.T * np.tile(pr.r_rate, pr.n_moves)) @ dk
        h[n_v:, n_v:] = 2.0 * pr.weights.slack_quadratic * np.eye(n_slack)
        self._h = 0.5 * (h + h.T)
        # the slack columns of the soft rows: + eps in the lower rows, - eps in the upper
        n_soft = self._n_soft_rows
        self._soft_slack_cols = np.zeros((2, n_soft, n_slack))
        group = np.tile(lay.soft_group_of, N)
        self._soft_slack_cols[0, np.arange(n_soft), M + group] = 1.0
        self._soft_slack_cols[1, np.arange(n_soft), M + group] = -1.0
        self._f_slack = np.zeros(n_v + n_slack)
        self._f_slack[n_v:] = np.concatenate([np.full(M, pr.weights.rho_obstacle),
                                              np.full(lay.n_soft_groups, pr.weights.rho_soft)])
        self._row_layout_cache: dict[int, tuple[F64, NDArray[np.int32], F64, F64]] = {}
        self._soft_margin = np.tile(lay.soft_margin, N)
        self._vel_group = lay.soft_group_index("velocity")
        # the command rows over w
        n_cmd = len(pr.command_g)
        self._cmd_w = np.zeros((n_cmd, n_v + n_slack))
        self._cmd_w[:, :n_v] = pr.command_g
        lo_u, hi_u = pr.input_bounds()
        self._bl = np.concatenate([np.tile(lo_u, pr.n_moves), np.zeros(n_slack)])
        self._bu = np.concatenate([np.tile(hi_u, pr.n_moves), np.full(n_slack, DENSE_INF)])
        self.backend.set_hessian(self._h)

    def _turned(self, t: F64) -> None:
        """The condensed matrices at the yaw of T: the base ones turned (states by T, the known
        terms by T too); the Hessian does not change."""
        pr, lay = self.problem, self.layout
        N, nz, nx = pr.n_stages, pr.nz, pr.nx
        n_v = pr.n_moves * pr.nu
        self._phi = np.ascontiguousarray((t @ self._phi0 @ t.T).reshape((N + 1) * nz, nz))
        gam = t @ self._gam0                                                # (N+1, nz, n_v)
        self._gam = np.ascontiguousarray(gam.reshape((N + 1) * nz, n_v))
        self._t_now = t
        self._psi_full: F64 | None = None  # the whole of Psi only when asked (known terms beyond the integrators)
        # the controller's known terms enter the integrators only: a quarter of Psi, which
        # keeps the per-step working set in cache
        t_int = t[nx:, nx:]
        self._psi_int = np.ascontiguousarray(
            ((t @ self._psi0_int).reshape(N + 1, nz, N, 3) @ t_int.T).reshape((N + 1) * nz, N * 3))
        # linear cost: f_v = q_lin dz - r_lin u_ref, with the stage weights and the Riccati matrix
        gq = self._gam.T * self._q_bar
        gq[:, N * nz:] = gam[N].T @ self.p_terminal
        self._q_lin = 2.0 * gq
        gam_soft = gam[1:, self._soft_cols]                                 # stages 1..N, soft-bounded states
        gam_soft_flat = gam_soft.reshape(N * lay.n_soft, n_v)
        # soft rows over w = [v, sigma, eps]: lower rows s + eps >= lo, upper rows s - eps <= hi
        w_soft = np.ascontiguousarray(np.concatenate(
            [np.broadcast_to(gam_soft_flat, (2, N * lay.n_soft, n_v)), self._soft_slack_cols],
            axis=2).reshape(2 * N * lay.n_soft, -1))
        px = lay.states.pos.start
        self._gam_xy = np.ascontiguousarray(np.concatenate([gam[1:, px], gam[1:, px + 1]]))  # (2N, n_v): x, then y
        # speed rows n' v_xy - eps_vel <= h (problem.speed_rows), stage after stage
        vx = lay.states.vel.start
        w_speed = np.zeros((self._n_speed_rows, n_v + pr.max_obstacles + lay.n_soft_groups))
        if self._n_speed_rows:
            w_speed[:, :n_v] = np.einsum("sj,kjv->ksv", pr.speed_normals, gam[1:, vx:vx + 2]).reshape(-1, n_v)
            w_speed[:, n_v + pr.max_obstacles + self._vel_group] = -1.0
        self._w_fixed = np.ascontiguousarray(np.concatenate([w_soft, self._cmd_w, w_speed]))

    def _psi_turned(self) -> F64:
        """Psi at the current yaw, ((N+1) nz, N nz), built when first needed."""
        full = self._psi_full
        if full is None:
            N, nz, t = self.problem.n_stages, self.problem.nz, self._t_now
            psi = (t @ self._psi0.reshape(N + 1, nz, N * nz)).reshape(N + 1, nz, N, nz) @ t.T
            full = self._psi_full = np.ascontiguousarray(psi.reshape((N + 1) * nz, N * nz))
        return full

    def _state_cost(self, z: F64) -> float:
        """z' Qfull z of stacked states (stage weights, the Riccati matrix at the end)."""
        zn = z[self.problem.n_stages * self.problem.nz:]
        return float(self._q_bar @ (z * z) + zn @ self.p_terminal @ zn)

    def _was_binding(self, n_rows: int, act: NDArray[np.int64], m: int, n_obs_rows: int, c0: int,
                     n_c: int) -> NDArray[np.bool_]:
        """The rows that bound the previous solution, one stage on: DAQP's warm working set."""
        N, n_s = self.problem.n_stages, self._n_soft_rows
        was = np.zeros(n_rows, dtype=bool)
        keys = self.obstacle_keys
        if self._active_prev_obs:  # only obstacles that had a binding row are kept
            was_obs = was[:n_obs_rows].reshape(m, N)
            slot_of = {keys[j]: r for r, j in enumerate(act.tolist()) if j < len(keys)}
            for key, hit in self._active_prev_obs.items():
                r = slot_of.get(key)
                if r is not None:
                    was_obs[r, :-1] = hit[1:]
        was[n_obs_rows:n_obs_rows + 2 * n_s] = self._active_prev_soft
        was[c0:c0 + n_c] = self._active_prev_cmd
        was[c0 + n_c:] = self._active_prev_speed
        return was

    def _remember(self, w: F64, tight: NDArray[np.bool_], act: NDArray[np.int64], m: int, n_obs_rows: int,
                  c0: int, n_c: int) -> None:
        """This solution and the rows that bind it, shifted a stage on, for the next warm start."""
        pr, lay, N, n_s = self.problem, self.layout, self.problem.n_stages, self._n_soft_rows
        keys = self.obstacle_keys
        self._w_prev = w
        tight_o = tight[:n_obs_rows].reshape(m, N)
        self._active_prev_obs = {keys[act[r]]: tight_o[r] for r in np.flatnonzero(tight_o.any(axis=1)).tolist()
                                 if act[r] < len(keys)}
        n_row = lay.n_soft
        soft_next = np.zeros(2 * n_s, dtype=bool)        # one stage on: stage k takes k+1's
        t_lo, t_hi = tight[n_obs_rows:n_obs_rows + n_s], tight[n_obs_rows + n_s:n_obs_rows + 2 * n_s]
        soft_next[:n_s - n_row], soft_next[n_s:-n_row] = t_lo[n_row:], t_hi[n_row:]
        self._active_prev_soft = soft_next
        self._active_prev_cmd = tight[c0:c0 + n_c].copy()
        if self._n_speed_rows:
            n_sides = len(pr.speed_normals)
            speed_next = np.zeros(self._n_speed_rows, dtype=bool)
            speed_next[:-n_sides] = tight[c0 + n_c + n_sides:]
            self._active_prev_speed = speed_next

    def _row_layout(self, m: int) -> tuple[F64, NDArray[np.int32], F64, F64]:
        """For m active obstacles, per candidate row (obstacle rows, soft lower, soft upper,
        command rows): its margin for the first guess, its DAQP sense when warm-started, and
        buffers for its lower and upper bounds with the absent sides at DAQP's infinity."""
        hit = self._row_layout_cache.get(m)
        if hit is None:
            n_s, n_o, n_c = self._n_soft_rows, m * self.problem.n_stages, len(self.problem.command_g)
            n_sp = self._n_speed_rows
            speed_margin = self.layout.soft[self._vel_group].row_margin
            margin = np.concatenate([np.full(n_o, self.ROW_MARGIN_OBSTACLE_M), self._soft_margin, self._soft_margin,
                                     np.full(n_c, self.ROW_MARGIN_COMMAND), np.full(n_sp, speed_margin)])
            flag = np.concatenate([np.full(n_o + n_s, DAQP_LOWER, np.int32),
                                   np.full(n_s + n_c + n_sp, DAQP_UPPER, np.int32)])
            lo = np.full(n_o + 2 * n_s + n_c + n_sp, -DENSE_INF)
            hi = np.full(n_o + 2 * n_s + n_c + n_sp, DENSE_INF)
            hi[n_o + 2 * n_s:n_o + 2 * n_s + n_c] = self.problem.command_h
            hit = self._row_layout_cache[m] = (margin, flag, lo, hi)
        return hit

    def solve(self) -> QpSolution:
        """The condensed QP over w = [v, sigma, eps] with only the rows that can bind.

        Candidate rows are judged on the predicted states: the first guess keeps the rows
        within a margin of their bound at the previous solution shifted one stage; after each
        solve any violated row is added and the QP re-solved, so the result is exact. Rows and
        bounds that bound the previous solution start in DAQP's working set.
        """
        self.last_solution = self._solve()
        return self.last_solution

    def _solve(self) -> QpSolution:
        pr, lay = self.problem, self.layout
        N, nz, nu, nx = pr.n_stages, pr.nz, pr.nu, pr.nx
        n_v = pr.n_moves * nu
        n_w = n_v + pr.max_obstacles + lay.n_soft_groups
        n_s = self._n_soft_rows
        c = self.known_terms
        if self.known_terms_int_only:                                      # states with v = 0
            psi, c_vec = self._psi_int, c[:, nx:].ravel()
        else:
            psi, c_vec = self._psi_turned(), c.ravel()
        zr = self.z_ref.ravel()
        z_free, dz, f = kernels.free_response(self._phi, self.z0, psi, c_vec, zr, self._q_lin, self._r_lin,
                                              self.u_ref.ravel(), self._f_slack, n_v)
        act = np.flatnonzero(self.obstacle_active)
        m = len(act)
        obs_a = self.obstacle_a
        # bounds of every candidate row in w (the free response moved to the right side)
        margin, flag, lo_all, hi_all = self._row_layout(m)
        n_obs_rows = m * N
        kernels.row_bounds(z_free, nz, lay.states.pos.start, obs_a, self.obstacle_b, act, self._soft_idx,
                           self.soft_lo, self.soft_hi, lo_all, hi_all)
        n_c, n_sp = len(pr.command_g), self._n_speed_rows
        c0 = n_obs_rows + 2 * n_s            # the first command row; the speed rows follow them
        if n_sp:
            vx = lay.states.vel.start
            free_v = z_free.reshape(N + 1, nz)[1:, vx:vx + 2]               # (N, 2)
            hi_all[c0 + n_c:] = pr.speed_h - (free_v @ pr.speed_normals.T).ravel()
        fixed_rows, gam_xy = self._w_fixed, self._gam_xy
        # the first input within a tick's rate of the last command; the change penalized
        bl, bu = self._bl.copy(), self._bu.copy()
        bl[:nu], bu[:nu] = self.first_input_bounds()
        prev = self._w_prev
        up = self.u_prev
        w_guess, guess = kernels.first_guess(f, bl, bu, nu, n_v, pr.r_rate, self._no_input if up is None else up,
                                             up is not None, self._no_w if prev is None else prev, prev is not None,
                                             self._t_blk, self._t_avg)
        v = kernels.row_values(w_guess, n_v, gam_xy, obs_a, act, fixed_rows)
        keep = kernels.near_bounds(v, lo_all, hi_all, margin)
        was = self._was_binding(len(v), act, m, n_obs_rows, c0, n_c)
        total_t, total_it = 0.0, 0
        warm = True
        for _round in range(self.MAX_ROUNDS):
            a_rows, bu_k, bl_k, sense = kernels.kept_rows(keep, n_obs_rows, N, n_v, n_w, fixed_rows, obs_a, act,
                                                          gam_xy, guess, was, flag, warm, bl, bu, lo_all, hi_all)
            res = self.backend.solve_dense(f, a_rows, bu_k, bl_k, sense)
            total_t += res.solve_time_s
            total_it += res.iterations
            w = res.w
            if not res.ok or w is None:
                if warm:  # a stale working set can be degenerate: retry cold once
                    warm = False
                    continue
                return QpSolution(None, False, res.status, total_it, total_t, np.nan)
            v = kernels.row_values(w, n_v, gam_xy, obs_a, act, fixed_rows)
            if not kernels.add_violated(v, lo_all, hi_all, keep):
                break
        else:
            return QpSolution(None, False, "row generation did not converge", total_it, total_t, np.nan)
        self.rows_used = len(a_rows)
        self._remember(w, kernels.tight_rows(v, lo_all, hi_all, keep), act, m, n_obs_rows, c0, n_c)
        x = kernels.sparse_vector(z_free, self._gam, self._t_blk, w, n_v, lay.u0, lay.sigma0, lay.n_var)
        h = self._h

        def objective() -> float:
            """The sparse form's objective (it leaves out the reference's constant cost)."""
            return float(0.5 * w @ (h @ w) + f @ w + self._state_cost(dz) - self._state_cost(zr))

        return QpSolution(x, True, res.status, total_it, total_t, objective)
