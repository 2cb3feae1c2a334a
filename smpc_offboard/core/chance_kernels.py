"""The chance constraints' per-step arithmetic (chance.py, paper eq. 4-6), compiled (numba).

The controller builds every obstacle row of the QP each step: offsets and distances from the
linearization points, the passing side, the unit normals (turned for an obstacle dead
ahead), the obstacle's spread along them and the tightened offsets b. In numpy that was some
forty small array calls a step. These kernels do the same IEEE operations in the same order
(no fast-math); the two-element products that numpy sends to BLAS (a (K, N, 2) array times a
2-vector or a 2x2 matrix, matmul's per-K gemv and gemm) go to the same BLAS calls here, with
the same operand layouts, since BLAS fuses their multiply-adds and a plain sum would not give
its bits. scipy.special's ufuncs (erfinv, ndtr, ndtri) stay in Python between the kernels,
and so do the values Python computes in its own way (math.hypot, the argsort's ties).
tests/test_chance_kernels.py holds each to the numpy it replaced; `python -m tools.digests
check` holds the flights.

Shapes: K obstacles, N stages; lin (N, 2) linearization points, mu (K, N, 2), sig (K, N, 2, 2).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def clearances(lin: np.ndarray, mu: np.ndarray, rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets lin - mu (K, N, 2), their lengths (K, N), and each obstacle's least clearance
    over the stages, min_k |lin_k - mu_k| - r (K,): the controller ranks obstacles by it."""
    k_n, n = mu.shape[0], mu.shape[1]
    off = np.empty((k_n, n, 2))
    dist = np.empty((k_n, n))
    clear = np.empty(k_n)
    for i in range(k_n):
        for k in range(n):
            ox, oy = lin[k, 0] - mu[i, k, 0], lin[k, 1] - mu[i, k, 1]
            off[i, k, 0], off[i, k, 1] = ox, oy
            dist[i, k] = np.hypot(ox, oy)
        clear[i] = dist[i].min() - rad[i]
    return off, dist, clear


@njit(cache=True)
def unit_normals(offsets: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """chance.unit_normals for (K, N, 2): offsets / max(length, 1e-12), (0, 1) where degenerate."""
    k_n, n = lengths.shape
    out = np.empty((k_n, n, 2))
    for i in range(k_n):
        for k in range(n):
            if lengths[i, k] <= 1e-9:
                out[i, k, 0], out[i, k, 1] = 0.0, 1.0
            else:
                d = np.maximum(lengths[i, k], 1e-12)
                out[i, k, 0], out[i, k, 1] = offsets[i, k, 0] / d, offsets[i, k, 1] / d
    return out


@njit(cache=True)
def choose_sides(rel_xy: np.ndarray, lateral_xy: np.ndarray, previous: np.ndarray, hysteresis_m: float) -> np.ndarray:
    """chance.choose_sides, with the unit vector to the left of travel given: +1 (left) or -1
    per obstacle, the previous choice kept unless the vehicle is hysteresis_m on the other side."""
    lateral = rel_xy @ lateral_xy  # numpy's gemv
    out = np.empty(rel_xy.shape[0])
    for i in range(out.shape[0]):
        prev = previous[i]
        if prev == 0.0:
            out[i] = 1.0 if lateral[i] >= 0.0 else -1.0
        else:
            out[i] = -prev if lateral[i] * prev < -hysteresis_m else prev
    return out


@njit(cache=True)
def steer_dead_ahead(a: np.ndarray, lin: np.ndarray, mu: np.ndarray, dx: float, dy: float, sides: np.ndarray,
                     min_angle_rad: float, cos_min: float, sin_min: float) -> np.ndarray:
    """chance.steer_dead_ahead_many with the unit direction of travel (dx, dy) and the cosine
    and sine of min_angle_rad given: a's normals of the stages whose obstacle lies ahead turned
    to the chosen side until they make min_angle_rad with the backward direction."""
    k_n, n = a.shape[0], a.shape[1]
    d = np.array([dx, dy])
    ahead = np.empty((k_n, n), dtype=np.bool_)
    any_ahead = False
    for i in range(k_n):
        ahead[i] = (lin - mu[i]) @ d < 0.0  # matmul's per-obstacle gemv
        any_ahead = any_ahead or ahead[i].any()
    if not any_ahead:
        return a
    frame = np.array([[-dx, -dy], [-dy, dx]]).T  # columns: back, left (Fortran order, as numpy's)
    out = a.copy()
    fixed = False
    for i in range(k_n):
        along = a[i] @ frame  # matmul's per-obstacle gemm
        tx = cos_min * -dx + sin_min * sides[i] * -dy
        ty = cos_min * -dy + sin_min * sides[i] * dx
        for k in range(n):
            if ahead[i, k] and np.arctan2(sides[i] * along[k, 1], along[k, 0]) < min_angle_rad:
                out[i, k, 0], out[i, k, 1] = tx, ty
                fixed = True
    return out if fixed else a


@njit(cache=True)
def normal_spread(a: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """chance.normal_spread for (K, N): a' Sigma a."""
    k_n, n = a.shape[0], a.shape[1]
    out = np.empty((k_n, n))
    for i in range(k_n):
        for k in range(n):
            ax, ay = a[i, k, 0], a[i, k, 1]
            out[i, k] = ax * ax * covs[i, k, 0, 0] + ax * ay * (covs[i, k, 0, 1] + covs[i, k, 1, 0]) \
                + ay * ay * covs[i, k, 1, 1]
    return out


@njit(cache=True)
def row_median(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=1) of a (K, N) array, bit for bit: the middle of each sorted row, or
    the mean of the two middle ones, (lo + hi) / 2."""
    k_n, n = x.shape
    out = np.empty(k_n)
    h = n // 2
    for i in range(k_n):
        s = np.sort(x[i])
        out[i] = s[h] if n % 2 else (s[h - 1] + s[h]) / 2.0
    return out


@njit(cache=True)
def spreads(spread_raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From a' Sigma a (K, N): floored at 1e-12, its square root sigma (the obstacle's spread
    along each normal, m), and each obstacle's median over the stages, sqrt(median(sigma^2))."""
    spread = np.maximum(spread_raw, 1e-12)
    sigma = np.sqrt(spread)
    return spread, sigma, np.sqrt(row_median(sigma * sigma))


@njit(cache=True)
def normals_and_spread(p0_xy: np.ndarray, mu: np.ndarray, sig: np.ndarray, off: np.ndarray, dist: np.ndarray,
                       lin: np.ndarray, dx: float, dy: float, lateral_xy: np.ndarray, previous: np.ndarray,
                       hysteresis_m: float, min_angle_rad: float, cos_min: float, sin_min: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The considered obstacles' rows before their risk: the passing sides (from the vehicle's
    position p0_xy relative to each obstacle's first-stage mean), the unit normals (steered)
    and the spread a' Sigma a along them. (sides, a, spread)."""
    k_n = mu.shape[0]
    rel = np.empty((k_n, 2))
    for i in range(k_n):
        rel[i, 0], rel[i, 1] = p0_xy[0] - mu[i, 0, 0], p0_xy[1] - mu[i, 0, 1]
    sides = choose_sides(rel, lateral_xy, previous, hysteresis_m)
    a = steer_dead_ahead(unit_normals(off, dist), lin, mu, dx, dy, sides, min_angle_rad, cos_min, sin_min)
    return sides, a, normal_spread(a, sig)


@njit(cache=True)
def offsets(a: np.ndarray, mu: np.ndarray, rad: np.ndarray, r_safe_m: float, z: np.ndarray, spread: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """chance.half_space_offsets for (K, N) with the back-off factor per obstacle z (K,) =
    Phi^-1(1 - delta): b = a' mu + (r + r_safe) + z sqrt(a' Sigma a); and a' mu + r, the
    risk ledger's base."""
    k_n, n = spread.shape
    b = np.empty((k_n, n))
    base = np.empty((k_n, n))
    for i in range(k_n):
        for k in range(n):
            am = a[i, k, 0] * mu[i, k, 0] + a[i, k, 1] * mu[i, k, 1]
            b[i, k] = am + (rad[i] + r_safe_m) + z[i] * np.sqrt(np.maximum(spread[i, k], 0.0))
            base[i, k] = am + rad[i]
    return b, base


@njit(cache=True)
def relative_offsets(a: np.ndarray, b: np.ndarray, p0_xy: np.ndarray, vel_xy: np.ndarray, stage_t: np.ndarray,
                     recovery_acc_m_s2: float) -> np.ndarray:
    """b - a' p0, the rows in the QP's frame (centred on the vehicle; > 0: the vehicle is past
    the row now). With recovery_acc_m_s2 > 0, a row the vehicle is past is relaxed to the ramp
    a' v t + a_rec t^2 / 2 it can climb back along (its velocity vel_xy, stage times stage_t)."""
    k_n, n = b.shape
    out = np.empty((k_n, n))
    past = False
    for i in range(k_n):
        out[i] = b[i] - a[i] @ p0_xy  # matmul's per-obstacle gemv
        past = past or (out[i] > 0.0).any()
    if recovery_acc_m_s2 > 0.0 and past:
        for i in range(k_n):
            v_n = a[i] @ vel_xy
            for k in range(n):
                if out[i, k] > 0.0:
                    ramp = v_n[k] * stage_t[k] + 0.5 * recovery_acc_m_s2 * stage_t[k] * stage_t[k]
                    out[i, k] = min(out[i, k], ramp)
    return out


@njit(cache=True)
def nearest_d2(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Per point (K, 2), the least squared distance to the others (M, 2): numpy's
    ((p[:, None] - o[None]) ** 2).sum(axis=2).min(axis=1)."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        best = np.inf
        for j in range(others.shape[0]):
            dx, dy = points[i, 0] - others[j, 0], points[i, 1] - others[j, 1]
            d2 = dx * dx + dy * dy
            if d2 < best or j == 0:  # np.min's first element, then the smaller
                best = d2
        out[i] = best
    return out


@njit(cache=True)
def gap_room(means_xy: np.ndarray, radii: np.ndarray, sel: np.ndarray, r_safe_m: float, gap_width_m: float
             ) -> np.ndarray:
    """Per considered obstacle sel[i], half of what its nearest neighbour's edge leaves for the
    vehicle: 0.5 ((|mu_i - mu_j| - r_i - r_j) - 2 r_safe - gap_width), j the nearest other
    (the first of equals, as np.argmin)."""
    out = np.empty(sel.shape[0])
    for i in range(sel.shape[0]):
        s = sel[i]
        best, jb = np.inf, -1
        for j in range(means_xy.shape[0]):
            dx, dy = means_xy[s, 0] - means_xy[j, 0], means_xy[s, 1] - means_xy[j, 1]
            d2 = np.inf if j == s else dx * dx + dy * dy
            if d2 < best or jb < 0:
                best, jb = d2, j
        gap = np.sqrt(best) - radii[s] - radii[jb]
        out[i] = 0.5 * (gap - 2.0 * r_safe_m - gap_width_m)
    return out


@njit(cache=True)
def plan_rows(a: np.ndarray, b_rel: np.ndarray, z_pos: np.ndarray, p0_xy: np.ndarray, near: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Where the solved plan lies on its obstacle rows. z_pos (N, 2): the plan's horizontal
    positions at stages 1..N in the QP's frame. Returns the residuals a' x - b (K, N), the
    rows' offsets in the world (b + a' p0), the rows the plan is on (|r| < 1 mm) and past
    (r < -1 mm), its boundary steps (r < 1 mm), their count, and whether any of the first
    `near` stages is within 5 cm of its row (the integrators are then frozen)."""
    k_n, n = b_rel.shape
    resid = np.empty((k_n, n))
    b_world = np.empty((k_n, n))
    tight = np.empty((k_n, n), dtype=np.bool_)
    inside = np.empty((k_n, n), dtype=np.bool_)
    boundary = np.empty((k_n, n), dtype=np.bool_)
    count, held = 0, False
    for i in range(k_n):
        b_world[i] = b_rel[i] + a[i] @ p0_xy  # matmul's per-obstacle gemv
        for k in range(n):
            r = a[i, k, 0] * z_pos[k, 0] + a[i, k, 1] * z_pos[k, 1] - b_rel[i, k]
            resid[i, k] = r
            tight[i, k], inside[i, k], boundary[i, k] = abs(r) < 1e-3, r < -1e-3, r < 1e-3
            count += r < 1e-3
            held = held or (k < near and r < 0.05)
    return resid, b_world, tight, inside, boundary, count, held


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels with the controller's argument types."""
    k, n = 2, 3
    lin, mu = np.ones((n, 2)), np.zeros((k, n, 2))
    sig = np.ones((k, n, 2, 2))
    p0 = np.ones(3)
    p0.setflags(write=False)  # the vehicle's state is read-only (types.VehicleState): its own specialization
    off, dist, _ = clearances(lin, mu, np.ones(k))
    sides, a, spread = normals_and_spread(p0[:2], mu, sig, off, dist, lin, 1.0, 0.0, np.array([0.0, 1.0]),
                                          np.zeros(k), 1.0, 0.3, 0.9, 0.3)
    b, _ = offsets(a, mu, np.ones(k), 0.5, np.ones(k), spread)
    relative_offsets(a, b, p0[:2], p0[:2], np.ones(n), 1.0)
    nearest_d2(np.ones((k, 2)), np.zeros((n, 2)))
    spreads(spread)
    plan_rows(a, b, np.ones((n, 2)), p0[:2], 1)
    gap_room(np.ones((k, 2)), np.ones(k), np.arange(k), 0.5, 1.0)
