"""The condensed QP's assembly around DAQP, compiled (numba).

CondensedQp.solve assembles DAQP's rows from the predicted states: the free response, the
linear cost, every candidate row's bounds and value, the rows kept, then, after each solve,
the rows violated, and at the end the rows that bind and the sparse form's vector. In numpy
that is some fifty small array calls a step, most of whose time is numpy's per-call cost, so
the assembly is compiled; tests/test_qp_kernels.py holds each kernel to the plain numpy form
it computes. DAQP is called from Python between them. Compiled on first use and cached beside
this file; `warm_up` does it ahead of time.

Row order of the candidate rows (CondensedQp._row_layout): obstacle rows (m obstacles x N
stages), soft lower (N x n_soft), soft upper, command rows, speed rows.
"""

from __future__ import annotations

import numpy as np
from numba import njit

DAQP_UPPER, DAQP_LOWER = 1, 3  # DAQP's sense flags (condensed.py's)


@njit(cache=True)
def free_response(phi: np.ndarray, z0: np.ndarray, psi: np.ndarray, c: np.ndarray, z_ref: np.ndarray,
                  q_lin: np.ndarray, r_lin: np.ndarray, u_ref: np.ndarray, f_slack: np.ndarray,
                  n_v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stacked states with v = 0 (Phi z0 + Psi C), their offset from the reference, and the
    linear cost f (f_v = q_lin dz - r_lin u_ref, the slacks' from f_slack)."""
    z_free = phi @ z0 + psi @ c
    dz = z_free - z_ref
    f = f_slack.copy()
    f[:n_v] = q_lin @ dz - r_lin @ u_ref
    return z_free, dz, f


@njit(cache=True)
def row_bounds(z_free: np.ndarray, nz: int, px: int, obstacle_a: np.ndarray, obstacle_b: np.ndarray,
               act: np.ndarray, soft_cols: np.ndarray, soft_lo: np.ndarray, soft_hi: np.ndarray,
               lo_all: np.ndarray, hi_all: np.ndarray) -> None:
    """The bounds of the obstacle and soft rows in w (the free response moved to the right
    side), written into lo_all and hi_all: obstacle rows b - a_x x_free - a_y y_free, soft
    rows lo - s_free and hi - s_free."""
    n_stages, n_soft = soft_lo.shape
    m = act.shape[0]
    for r in range(m):
        j = act[r]
        for k in range(n_stages):
            i = (k + 1) * nz + px
            lo_all[r * n_stages + k] = (obstacle_b[j, k] - obstacle_a[j, k, 0] * z_free[i]) \
                - obstacle_a[j, k, 1] * z_free[i + 1]
    n_o, n_s = m * n_stages, n_stages * n_soft
    for k in range(n_stages):
        for c in range(n_soft):
            s = z_free[(k + 1) * nz + soft_cols[c]]
            lo_all[n_o + k * n_soft + c] = soft_lo[k, c] - s
            hi_all[n_o + n_s + k * n_soft + c] = soft_hi[k, c] - s


@njit(cache=True)
def row_values(w: np.ndarray, n_v: int, gam_xy: np.ndarray, obstacle_a: np.ndarray, act: np.ndarray,
               fixed_rows: np.ndarray) -> np.ndarray:
    """Every candidate row at w: obstacle rows from the predicted positions (a_x x + a_y y +
    the obstacle's slack), the others from their fixed matrix."""
    n_stages = gam_xy.shape[0] // 2
    m = act.shape[0]
    pxy = gam_xy @ w[:n_v]                                     # x at stages 1..N, then y
    rest = fixed_rows @ w
    out = np.empty(m * n_stages + rest.shape[0])
    for r in range(m):
        j = act[r]
        s = w[n_v + j]
        for k in range(n_stages):
            out[r * n_stages + k] = (obstacle_a[j, k, 0] * pxy[k] + obstacle_a[j, k, 1] * pxy[n_stages + k]) + s
    out[m * n_stages:] = rest
    return out


@njit(cache=True)
def first_guess(f: np.ndarray, bl: np.ndarray, bu: np.ndarray, nu: int, n_v: int, r_rate: np.ndarray,
                u_prev: np.ndarray, has_u_prev: bool, w_prev: np.ndarray, has_w_prev: bool, t_blk: np.ndarray,
                t_avg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The previous command's rate term in f (in place), and the first guess of w and of
    DAQP's working set: the previous plan one stage on, last input held, inside the bounds;
    bounds it touches start active (no previous plan: the slacks at zero)."""
    if has_u_prev:
        for i in range(nu):
            f[i] -= 2.0 * r_rate[i] * u_prev[i]
    n_w = f.shape[0]
    w_guess = np.zeros(n_w)
    guess = np.zeros(n_w, dtype=np.int32)
    if has_w_prev:
        u_pl = t_blk @ w_prev[:n_v]
        shifted = np.concatenate((u_pl[nu:], u_pl[-nu:]))
        w_guess[:n_v] = np.minimum(np.maximum(t_avg @ shifted, bl[:n_v]), bu[:n_v])
        for i in range(n_v):
            if w_guess[i] >= bu[i] - 1e-9:
                guess[i] = DAQP_UPPER
            elif w_guess[i] <= bl[i] + 1e-9:
                guess[i] = DAQP_LOWER
        for i in range(n_v, n_w):
            if w_prev[i] <= 1e-9:
                guess[i] = DAQP_LOWER
    else:  # slacks start at zero: the L1 cost would add them one DAQP iteration at a time
        guess[n_v:] = DAQP_LOWER
    return w_guess, guess


@njit(cache=True)
def near_bounds(v: np.ndarray, lo_all: np.ndarray, hi_all: np.ndarray, margin: np.ndarray) -> np.ndarray:
    """The rows within their margin of a bound at v: the first guess of the rows kept."""
    return (v - lo_all < margin) | (hi_all - v < margin)


@njit(cache=True)
def kept_rows(keep: np.ndarray, n_obs_rows: int, n_stages: int, n_v: int, n_w: int, fixed_rows: np.ndarray,
              obstacle_a: np.ndarray, act: np.ndarray, gam_xy: np.ndarray, guess: np.ndarray, was: np.ndarray,
              flag: np.ndarray, warm: bool, bl: np.ndarray, bu: np.ndarray, lo_all: np.ndarray,
              hi_all: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """DAQP's problem on the kept rows: their matrix over w (obstacle rows built from the
    predicted positions, the others copied), the bounds (simple ones first) and the senses
    (the guess, and the rows that bound the previous solution, when warm)."""
    idx = np.flatnonzero(keep)
    n_k = idx.shape[0]
    a_rows = np.empty((n_k, n_w))
    bu_k = np.empty(n_w + n_k)
    bl_k = np.empty(n_w + n_k)
    sense = np.zeros(n_w + n_k, dtype=np.int32)
    bu_k[:n_w] = bu
    bl_k[:n_w] = bl
    if warm:
        sense[:n_w] = guess
    for q in range(n_k):
        i = idx[q]
        bu_k[n_w + q] = hi_all[i]
        bl_k[n_w + q] = lo_all[i]
        if warm and was[i]:
            sense[n_w + q] = flag[i]
        if i < n_obs_rows:
            r, k = i // n_stages, i % n_stages
            j = act[r]
            ax, ay = obstacle_a[j, k, 0], obstacle_a[j, k, 1]
            for c in range(n_v):
                a_rows[q, c] = ax * gam_xy[k, c] + ay * gam_xy[n_stages + k, c]
            for c in range(n_v, n_w):
                a_rows[q, c] = 0.0
            a_rows[q, n_v + j] = 1.0                          # the obstacle's slack
        else:
            a_rows[q] = fixed_rows[i - n_obs_rows]
    return a_rows, bu_k, bl_k, sense


@njit(cache=True)
def add_violated(v: np.ndarray, lo_all: np.ndarray, hi_all: np.ndarray, keep: np.ndarray) -> bool:
    """Rows violated at the solution and not kept yet are kept now (in place); whether any was."""
    added = False
    for i in range(v.shape[0]):
        if not keep[i] and (v[i] < lo_all[i] - 1e-7 or v[i] > hi_all[i] + 1e-7):
            keep[i] = True
            added = True
    return added


@njit(cache=True)
def tight_rows(v: np.ndarray, lo_all: np.ndarray, hi_all: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The kept rows that bind at the solution (within 1e-7 of a bound)."""
    return keep & ((v - lo_all < 1e-7) | (hi_all - v < 1e-7))


@njit(cache=True)
def sparse_vector(z_free: np.ndarray, gam: np.ndarray, t_blk: np.ndarray, w: np.ndarray, n_v: int, u0: int,
                  sigma0: int, n_var: int) -> np.ndarray:
    """The sparse form's decision vector of w: states, inputs per stage, slacks."""
    x = np.zeros(n_var)
    x[:u0] = z_free + gam @ w[:n_v]
    x[u0:sigma0] = t_blk @ w[:n_v]
    x[sigma0:] = w[n_v:]
    return x


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not at the first step: a process
    that runs in real time calls this before it says it is ready."""
    nz, n_stages, n_v, n_w, nu = 2, 2, 2, 4, 1
    r = (n_stages + 1) * nz
    # q_lin and r_lin in Fortran order, as CondensedQp makes them (a transpose times weights)
    z_free, dz, f = free_response(np.eye(r, nz), np.ones(nz), np.eye(r, 3), np.ones(3), np.zeros(r),
                                  np.asfortranarray(np.ones((n_v, r))), np.asfortranarray(np.ones((n_v, 2))),
                                  np.ones(2), np.zeros(n_w), n_v)
    a = np.ones((2, n_stages, 2))
    act = np.arange(1, dtype=np.int64)
    n_rows = n_stages + 2 * n_stages + 1
    lo, hi = np.full(n_rows, -1e30), np.full(n_rows, 1e30)
    row_bounds(z_free, nz, 0, a, np.zeros((2, n_stages)), act, np.arange(1, dtype=np.int64),
               np.zeros((n_stages, 1)), np.ones((n_stages, 1)), lo, hi)
    gam_xy, fixed = np.ones((2 * n_stages, n_v)), np.ones((n_rows - n_stages, n_w))
    bl, bu = np.full(n_w, -1.0), np.full(n_w, 1.0)
    w, guess = first_guess(f, bl, bu, nu, n_v, np.ones(nu), np.zeros(nu), True, np.zeros(n_w), True,
                           np.eye(n_v), np.eye(n_v))
    v = row_values(w, n_v, gam_xy, a, act, fixed)
    keep = near_bounds(v, lo, hi, np.full(n_rows, 0.1))
    keep[0] = True
    kept_rows(keep, n_stages, n_stages, n_v, n_w, fixed, a, act, gam_xy, guess, np.zeros(n_rows, dtype=np.bool_),
              np.ones(n_rows, dtype=np.int32), True, bl, bu, lo, hi)
    add_violated(v, lo, hi, keep)
    tight_rows(v, lo, hi, keep)
    sparse_vector(z_free, np.ones((r, n_v)), np.eye(n_v), w, n_v, r, r + n_v, r + n_w)

