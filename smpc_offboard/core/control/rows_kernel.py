"""The obstacle rows' arithmetic in two compiled calls (numba): core.chance's numpy, fused.

`geometry` is chance.clearances, the ranking, chance.choose_sides, chance.unit_normals,
chance.steer_dead_ahead and chance.normal_spread with each obstacle's median spread;
`offsets` is chance.half_space_offsets and chance.relative_offsets; `plan_rows` is
chance.plan_on_rows; `nearest_distance` and `gap_room` are chance's, for the risk allocation. The numpy forms are the
specification (tests/test_rows_kernel.py holds these to them, within rounding); this exists
because the rows are rebuilt every control step, where numpy's per-call cost on arrays of a
few dozen elements was most of the time.

Shapes: P predictions, K <= M considered, N stages; lin (N, 2), mu (P, N, 2), sig (P, N, 2, 2).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def geometry(lin: np.ndarray, mu: np.ndarray, sig: np.ndarray, radii: np.ndarray, max_obstacles: int,
             p0_xy: np.ndarray, dx: float, dy: float, previous_sides: np.ndarray, hysteresis_m: float,
             min_angle_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(selected (K,), sides (K,), normals a (K, N, 2), a' Sigma a floored at 1e-12 (K, N), and
    each obstacle's spread along its normals sqrt(median_k a' Sigma a) (K,)) of the M
    predictions of least clearance; previous_sides (P,) per prediction (0: none yet)."""
    p_n, n = mu.shape[0], mu.shape[1]
    clearance = np.empty(p_n)
    for i in range(p_n):
        best = np.inf
        for k in range(n):
            best = min(best, np.hypot(lin[k, 0] - mu[i, k, 0], lin[k, 1] - mu[i, k, 1]))
        clearance[i] = best - radii[i]
    sel = np.argsort(clearance, kind="mergesort")[:max_obstacles]   # stable: the first of equals
    k_n = sel.shape[0]
    sides = np.empty(k_n)
    a = np.empty((k_n, n, 2))
    spread = np.empty((k_n, n))
    sigma_obs = np.empty(k_n)
    left_x, left_y, back_x, back_y = -dy, dx, -dx, -dy
    cos_m, sin_m = np.cos(min_angle_rad), np.sin(min_angle_rad)
    for r in range(k_n):
        i = sel[r]
        lateral = (p0_xy[0] - mu[i, 0, 0]) * left_x + (p0_xy[1] - mu[i, 0, 1]) * left_y
        prev = previous_sides[i]
        if prev == 0.0:
            side = 1.0 if lateral >= 0.0 else -1.0
        else:
            side = -prev if lateral * prev < -hysteresis_m else prev
        sides[r] = side
        for k in range(n):
            ox, oy = lin[k, 0] - mu[i, k, 0], lin[k, 1] - mu[i, k, 1]
            d = np.hypot(ox, oy)
            if d <= 1e-9:
                ax, ay = 0.0, 1.0
            else:
                ax, ay = ox / d, oy / d
            ahead = ox * dx + oy * dy < 0.0
            if ahead and np.arctan2(side * (ax * left_x + ay * left_y), ax * back_x + ay * back_y) < min_angle_rad:
                ax, ay = cos_m * back_x + sin_m * side * left_x, cos_m * back_y + sin_m * side * left_y
            a[r, k, 0], a[r, k, 1] = ax, ay
            s = ax * ax * sig[i, k, 0, 0] + ax * ay * (sig[i, k, 0, 1] + sig[i, k, 1, 0]) + ay * ay * sig[i, k, 1, 1]
            spread[r, k] = max(s, 1e-12)
        sigma_obs[r] = np.sqrt(np.median(spread[r]))
    return sel, sides, a, spread, sigma_obs


@njit(cache=True)
def offsets(a: np.ndarray, mu: np.ndarray, radii: np.ndarray, r_safe_m: float, z: np.ndarray, spread: np.ndarray,
            p0_xy: np.ndarray, vel_xy: np.ndarray, stage_t: np.ndarray, recovery_acc_m_s2: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 6 per obstacle and stage, for the K considered (mu and radii theirs): (b - a' p0 in
    the QP's frame with the recovery ramp, the same in the world, a' mu + r_obs)."""
    k_n, n = spread.shape
    b_rel = np.empty((k_n, n))
    b_world = np.empty((k_n, n))
    base = np.empty((k_n, n))
    for r in range(k_n):
        for k in range(n):
            ax, ay = a[r, k, 0], a[r, k, 1]
            am = ax * mu[r, k, 0] + ay * mu[r, k, 1]
            base[r, k] = am + radii[r]
            rel = base[r, k] + r_safe_m + z[r] * np.sqrt(max(spread[r, k], 0.0)) - (ax * p0_xy[0] + ay * p0_xy[1])
            if recovery_acc_m_s2 > 0.0 and rel > 0.0:
                t = stage_t[k]
                rel = min(rel, (ax * vel_xy[0] + ay * vel_xy[1]) * t + 0.5 * recovery_acc_m_s2 * t * t)
            b_rel[r, k] = rel
            b_world[r, k] = rel + ax * p0_xy[0] + ay * p0_xy[1]
    return b_rel, b_world, base


@njit(cache=True)
def plan_rows(a: np.ndarray, b_rel: np.ndarray, plan_xy: np.ndarray, near_stages: int
              ) -> tuple[np.ndarray, np.ndarray, bool]:
    """chance.plan_on_rows: the residuals a' x - b (K, N), the boundary steps (residual < 1 mm),
    and whether any of the first near_stages is within 5 cm of its row."""
    k_n, n = b_rel.shape
    resid = np.empty((k_n, n))
    held = False
    for r in range(k_n):
        for k in range(n):
            resid[r, k] = a[r, k, 0] * plan_xy[k, 0] + a[r, k, 1] * plan_xy[k, 1] - b_rel[r, k]
            held = held or (k < near_stages and resid[r, k] < 0.05)
    return resid, resid < 1e-3, held


@njit(cache=True)
def nearest_distance(points: np.ndarray, others: np.ndarray) -> np.ndarray:
    """chance.nearest_distance: per point (K, 2), the least distance to the others (M, 2)."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        best = np.inf
        for j in range(others.shape[0]):
            dx, dy = points[i, 0] - others[j, 0], points[i, 1] - others[j, 1]
            best = min(best, dx * dx + dy * dy)
        out[i] = np.sqrt(best)
    return out


@njit(cache=True)
def gap_room(means_xy: np.ndarray, radii: np.ndarray, sel: np.ndarray, r_safe_m: float, gap_width_m: float
             ) -> np.ndarray:
    """chance.gap_room: per considered obstacle, half of what the gap to its nearest neighbour
    leaves beyond 2 r_safe and gap_width_m."""
    out = np.empty(sel.shape[0])
    for r in range(sel.shape[0]):
        s = sel[r]
        best, jb = np.inf, s
        for j in range(means_xy.shape[0]):
            if j != s:
                d = np.hypot(means_xy[s, 0] - means_xy[j, 0], means_xy[s, 1] - means_xy[j, 1])
                if d < best:
                    best, jb = d, j
        out[r] = 0.5 * ((best - radii[s] - radii[jb]) - 2.0 * r_safe_m - gap_width_m)
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels with the controller's argument types."""
    p, n = 2, 3
    lin, mu, sig = np.ones((n, 2)), np.zeros((p, n, 2)), np.ones((p, n, 2, 2))
    p0 = np.ones(3)
    p0.setflags(write=False)  # the vehicle's state is read-only (contracts.types.VehicleState)
    sel, _, a, spread, _ = geometry(lin, mu, sig, np.ones(p), 10, p0[:2], 1.0, 0.0, np.zeros(p), 1.0, 0.6)
    b_rel, _, _ = offsets(a, mu[sel], np.ones(p)[sel], 0.5, np.ones(len(sel)), spread, p0[:2], p0[:2], np.ones(n),
                          1.0)
    plan_rows(a, b_rel, np.ones((n, 2)), 1)
    nearest_distance(np.ones((p, 2)), np.zeros((n, 2)))
    gap_room(np.ones((p, 2)), np.ones(p), sel, 0.5, 1.0)
