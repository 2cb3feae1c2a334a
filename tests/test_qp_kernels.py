"""core.qp.kernels against their specification, the plain numpy forms written out below, on
seeded operands of the controller's shapes: values within rounding (rtol 1e-12), masks and
senses exactly."""

from __future__ import annotations

import numpy as np
import pytest

from smpc_offboard.core.qp import kernels

N, NZ, NU, M, N_MOVES, N_SOFT = 30, 11, 3, 4, 7, 8
N_V = N_MOVES * NU
N_W = N_V + M + 3
R = (N + 1) * NZ
PX = 0


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal within rounding (floats) or exactly (masks, senses, integers)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        return bool(np.allclose(a, b, rtol=1e-12, atol=1e-12))
    return bool(np.array_equal(a, b))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261219)


def test_free_response_and_cost_are_numpys(rng: np.random.Generator) -> None:
    for _ in range(50):
        phi, z0 = rng.normal(size=(R, NZ)), rng.normal(size=NZ)
        psi, c = rng.normal(size=(R, N * 3)), rng.normal(size=N * 3)
        zr, ur = rng.normal(size=R), rng.normal(size=N * NU)
        # as CondensedQp makes them: a transpose times weights, so in Fortran order
        q_lin = 2.0 * (rng.normal(size=(R, N_V)).T * rng.random(R))
        r_lin = 2.0 * rng.normal(size=(N * NU, N_V)).T * rng.random(N * NU)
        assert q_lin.flags.f_contiguous and r_lin.flags.f_contiguous
        f_slack = rng.random(N_W)
        z_free, dz, f = kernels.free_response(phi, z0, psi, c, zr, q_lin, r_lin, ur, f_slack, N_V)
        z_np = phi @ z0 + psi @ c
        f_np = f_slack.copy()
        f_np[:N_V] = q_lin @ (z_np - zr) - r_lin @ ur
        assert same_bits(z_free, z_np) and same_bits(dz, z_np - zr) and same_bits(f, f_np)


def test_row_bounds_are_numpys(rng: np.random.Generator) -> None:
    z_free = rng.normal(size=R)
    obstacle_a, obstacle_b = rng.normal(size=(M, N, 2)), rng.normal(size=(M, N))
    act = np.array([0, 2, 3])
    soft = np.array([0, 1, 2, 3, 4, 5, 6, 7], dtype=np.int64)
    soft_lo, soft_hi = rng.normal(size=(N, N_SOFT)), rng.normal(size=(N, N_SOFT))
    m, n_s = len(act), N * N_SOFT
    n_rows = m * N + 2 * n_s + 5
    lo, hi = np.full(n_rows, -1e30), np.full(n_rows, 1e30)
    kernels.row_bounds(z_free, NZ, PX, obstacle_a, obstacle_b, act, soft, soft_lo, soft_hi, lo, hi)
    zf = z_free.reshape(N + 1, NZ)[1:]
    ax, ay = obstacle_a[act, :, 0], obstacle_a[act, :, 1]
    lo_np, hi_np = np.full(n_rows, -1e30), np.full(n_rows, 1e30)
    np.subtract(obstacle_b[act] - ax * zf[:, PX], ay * zf[:, PX + 1], out=lo_np[:m * N].reshape(m, N))
    lo_np[m * N:m * N + n_s] = (soft_lo - zf[:, soft]).ravel()
    hi_np[m * N + n_s:m * N + 2 * n_s] = (soft_hi - zf[:, soft]).ravel()
    assert same_bits(lo, lo_np) and same_bits(hi, hi_np)
    assert (hi[:m * N] == 1e30).all() and (lo[m * N + n_s:] == -1e30).all()  # the absent sides untouched


def test_row_values_and_the_rows_kept_are_numpys(rng: np.random.Generator) -> None:
    obstacle_a = rng.normal(size=(M, N, 2))
    act = np.array([1, 3])
    m = len(act)
    gam_xy, fixed = rng.normal(size=(2 * N, N_V)), rng.normal(size=(2 * N * N_SOFT + 9, N_W))
    w = rng.normal(size=N_W)
    v = kernels.row_values(w, N_V, gam_xy, obstacle_a, act, fixed)
    ax, ay = obstacle_a[act, :, 0], obstacle_a[act, :, 1]
    pxy = gam_xy @ w[:N_V]
    v_np = np.concatenate([(ax * pxy[:N] + ay * pxy[N:] + w[N_V + act][:, None]).ravel(), fixed @ w])
    assert same_bits(v, v_np)
    lo, hi = v_np - rng.random(len(v_np)), v_np + rng.random(len(v_np))
    margin = np.full(len(v_np), 0.3)
    keep = kernels.near_bounds(v, lo, hi, margin)
    assert same_bits(keep, (v_np - lo < margin) | (hi - v_np < margin)) and 0 < keep.sum() < len(keep)

    # DAQP's problem on the kept rows
    n_obs = m * N
    guess = rng.integers(0, 4, N_W).astype(np.int32)
    was, flag = rng.random(len(v)) < 0.3, rng.choice(np.array([1, 3], dtype=np.int32), len(v))
    bl, bu = -rng.random(N_W), rng.random(N_W)
    for warm in (True, False):
        a_rows, bu_k, bl_k, sense = kernels.kept_rows(keep, n_obs, N, N_V, N_W, fixed, obstacle_a, act, gam_xy,
                                                      guess, was, flag, warm, bl, bu, lo, hi)
        idx = np.flatnonzero(keep)
        n_o = int(np.searchsorted(idx, n_obs))
        a_np = np.empty((len(idx), N_W))
        a_np[n_o:] = fixed[idx[n_o:] - n_obs]
        r_obs, k_obs = np.divmod(idx[:n_o], N)
        a_np[:n_o, :N_V] = ax[r_obs, k_obs, None] * gam_xy[k_obs] + ay[r_obs, k_obs, None] * gam_xy[N + k_obs]
        a_np[:n_o, N_V:] = 0.0
        a_np[np.arange(n_o), N_V + act[r_obs]] = 1.0
        sense_np = (np.concatenate([guess, np.where(was[idx], flag[idx], 0)]) if warm
                    else np.zeros(N_W + len(idx), dtype=np.int32))
        assert same_bits(a_rows, a_np) and same_bits(sense, sense_np)
        assert same_bits(bu_k, np.concatenate([bu, hi[idx]])) and same_bits(bl_k, np.concatenate([bl, lo[idx]]))

    # after a solve: the violated rows join, the binding ones are found
    w2 = w + 0.5 * rng.normal(size=N_W)
    v2 = kernels.row_values(w2, N_V, gam_xy, obstacle_a, act, fixed)
    add_np = ((v2 < lo - 1e-7) | (v2 > hi + 1e-7)) & ~keep
    keep2 = keep.copy()
    assert kernels.add_violated(v2, lo, hi, keep2) == bool(add_np.any())
    assert same_bits(keep2, keep | add_np)
    assert not kernels.add_violated(v2, lo, hi, keep2)  # nothing left to add
    tight = kernels.tight_rows(v2, lo, hi, keep2)
    assert same_bits(tight, keep2 & ((v2 - lo < 1e-7) | (hi - v2 < 1e-7)))


def test_the_first_guess_is_numpys(rng: np.random.Generator) -> None:
    t_blk = np.kron(np.eye(N_MOVES)[np.repeat(np.arange(N_MOVES), [1, 1, 2, 4, 6, 8, 8])], np.eye(NU))
    t_avg = np.linalg.solve(t_blk.T @ t_blk, t_blk.T)
    r_rate = rng.random(NU)
    for trial in range(40):
        f0 = rng.normal(size=N_W)
        bl, bu = -rng.random(N_W), rng.random(N_W)
        prev = 1.5 * rng.normal(size=N_W)
        prev[N_V + (trial % 4)] = 0.0                        # a slack at zero: its bound starts active
        u_prev = rng.normal(size=NU)
        f = f0.copy()
        w_guess, guess = kernels.first_guess(f, bl, bu, NU, N_V, r_rate, u_prev, True, prev, True, t_blk, t_avg)
        f_np = f0.copy()
        f_np[:NU] -= 2.0 * r_rate * u_prev
        w_np, g_np = np.zeros(N_W), np.zeros(N_W, dtype=np.int32)
        u_pl = t_blk @ prev[:N_V]
        w_np[:N_V] = t_avg @ np.concatenate([u_pl[NU:], u_pl[-NU:]])
        w_np[:N_V] = np.minimum(np.maximum(w_np[:N_V], bl[:N_V]), bu[:N_V])
        g_np[:N_V][w_np[:N_V] <= bl[:N_V] + 1e-9] = kernels.DAQP_LOWER
        g_np[:N_V][w_np[:N_V] >= bu[:N_V] - 1e-9] = kernels.DAQP_UPPER
        g_np[N_V:][prev[N_V:] <= 1e-9] = kernels.DAQP_LOWER
        assert same_bits(f, f_np) and same_bits(w_guess, w_np) and same_bits(guess, g_np)
        assert (guess == kernels.DAQP_UPPER).any() and (guess == kernels.DAQP_LOWER).any()
    # no previous plan and no previous command: f untouched, the slacks start at their bound
    f = f0.copy()
    w_guess, guess = kernels.first_guess(f, bl, bu, NU, N_V, r_rate, np.zeros(NU), False, np.zeros(0), False,
                                         t_blk, t_avg)
    assert same_bits(f, f0) and not w_guess.any()
    assert (guess[:N_V] == 0).all() and (guess[N_V:] == kernels.DAQP_LOWER).all()


def test_the_sparse_vector_is_numpys(rng: np.random.Generator) -> None:
    u0, sigma0, n_var = R, R + N * NU, R + N * NU + (N_W - N_V)
    z_free, gam = rng.normal(size=R), rng.normal(size=(R, N_V))
    t_blk, w = rng.normal(size=(N * NU, N_V)), rng.normal(size=N_W)
    x = kernels.sparse_vector(z_free, gam, t_blk, w, N_V, u0, sigma0, n_var)
    x_np = np.zeros(n_var)
    x_np[:u0], x_np[u0:sigma0], x_np[sigma0:] = z_free + gam @ w[:N_V], t_blk @ w[:N_V], w[N_V:]
    assert same_bits(x, x_np)


def test_warm_up_compiles_every_kernel_in_the_layouts_a_flight_uses() -> None:
    kernels.warm_up()
    jitted = {n: getattr(kernels, n) for n in dir(kernels) if hasattr(getattr(kernels, n), "signatures")}
    assert len(jitted) == 9 and all(k.signatures for k in jitted.values())
    # the controller's q_lin and r_lin are in Fortran order: warm_up compiled that variant
    assert {sig[5].layout for sig in jitted["free_response"].signatures} >= {"F"}
