"""Linearized chance constraints for cylindrical obstacles (paper eq. 4-6), in plain numpy.

For obstacle mean mu_k and covariance Sigma_k at stage k, linearized at a point pbar_k,
a_k = (pbar_k - mu_k) / |pbar_k - mu_k| and the deterministic constraint on the drone's
horizontal position x_k is (eq. 6)

    a_k' x_k >= a_k' mu_k + r_obs + r_safe + Phi^-1(1 - delta) sqrt(a_k' Sigma_k a_k)

so that the obstacle's true position falls on the drone's side of the tangent half-space
with probability 1 - delta. These functions are the specification of the obstacle rows;
`core.control.rows_kernel` computes the same in one compiled call and is tested against them.

Shapes: K obstacles, N stages; lin (N, 2) linearization points, mu (K, N, 2), sig (K, N, 2, 2).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr, ndtri

F64 = NDArray[np.float64]
SIGMA_FLOOR_M = 1e-6   # a spread below this is taken as this (a point obstacle still has a side)


def back_off_factor(delta: float | F64) -> float | F64:
    """Phi^-1(1 - delta), the back-off per sqrt(a' Sigma a) (eq. 6). A scalar delta must lie in
    (0, 0.5] (a config error otherwise); an array (one per obstacle) is clipped there."""
    if np.ndim(delta) == 0:
        d = float(delta)  # type: ignore[arg-type]
        if not 0.0 < d <= 0.5:
            raise ValueError(f"delta must be in (0, 0.5], got {d}")
        return float(-ndtri(d))
    return np.asarray(-ndtri(np.clip(delta, 1e-12, 0.5)))


def clearances(lin: F64, mu: F64, radii: F64) -> tuple[F64, F64, F64]:
    """Offsets lin - mu (K, N, 2), their lengths (K, N), and each obstacle's least clearance
    over the stages, min_k |lin_k - mu_k| - r (K,): the controller ranks obstacles by it."""
    off = lin[None] - mu
    dist = np.hypot(off[..., 0], off[..., 1])
    return off, dist, dist.min(axis=1) - radii


def unit_normals(off: F64, dist: F64) -> F64:
    """a = off / |off| (eq. 4's linearization), (0, 1) where the point is on the mean."""
    out = np.empty_like(off)
    degenerate = dist <= 1e-9
    safe = np.where(degenerate, 1.0, dist)
    out[...] = off / safe[..., None]
    out[degenerate] = (0.0, 1.0)
    return out


def choose_sides(rel_xy: F64, left_xy: F64, previous: F64, hysteresis_m: float) -> F64:
    """Which side (+1 left, -1 right of travel) to pass each obstacle, from the vehicle's
    position relative to its mean (K, 2); the previous choice (0: none yet) is kept unless the
    vehicle is hysteresis_m on the other side."""
    lateral = rel_xy @ left_xy
    fresh = np.where(lateral >= 0.0, 1.0, -1.0)
    flipped = lateral * previous < -hysteresis_m
    return np.where(previous == 0.0, fresh, np.where(flipped, -previous, previous))


def steer_dead_ahead(a: F64, lin: F64, mu: F64, direction_xy: F64, sides: F64, min_angle_rad: float) -> F64:
    """Normals of an obstacle ahead turned so that the vehicle goes round it on its side.

    An obstacle straight ahead gives a normal against the direction of travel, a wall the
    vehicle would brake at. Where the obstacle lies ahead of a stage's linearization point,
    a normal within min_angle_rad of the backward direction (on the chosen side) is replaced
    by the one at min_angle_rad toward that side."""
    d = np.asarray(direction_xy, float)
    back, left = -d, np.array([-d[1], d[0]])
    ahead = (lin[None] - mu) @ d < 0.0                                   # (K, N)
    angle = np.arctan2(sides[:, None] * (a @ left), a @ back)            # from straight back, toward the side
    turn = ahead & (angle < min_angle_rad)
    if not turn.any():
        return a
    target = np.cos(min_angle_rad) * back[None] + np.sin(min_angle_rad) * sides[:, None] * left[None]  # (K, 2)
    return np.where(turn[..., None], target[:, None, :], a)


def normal_spread(a: F64, cov: F64) -> F64:
    """a' Sigma a: the obstacle's variance along each normal (eq. 6)."""
    return np.einsum("...i,...ij,...j->...", a, cov, a)


def half_space_offsets(a: F64, mu: F64, radii: F64, r_safe_m: float, z: F64, spread: F64) -> tuple[F64, F64]:
    """Eq. 6 per obstacle and stage: b = a' mu + r_obs + r_safe + z sqrt(a' Sigma a), with the
    back-off factor z = Phi^-1(1 - delta) per obstacle (K,); and a' mu + r_obs, the boundary
    of a collision (the ledger's)."""
    am = np.einsum("knj,knj->kn", a, mu)
    base = am + radii[:, None]
    return base + r_safe_m + z[:, None] * np.sqrt(np.maximum(spread, 0.0)), base


def relative_offsets(a: F64, b: F64, p0_xy: F64, vel_xy: F64, stage_t: F64, recovery_acc_m_s2: float) -> F64:
    """b - a' p0: the rows in the QP's frame, centred on the vehicle (> 0: the vehicle is past
    the row now). With recovery_acc_m_s2 > 0 a row the vehicle is past is relaxed to the ramp
    a' v t + a_rec t^2 / 2 along which it can climb back out."""
    rel = b - a @ p0_xy
    if recovery_acc_m_s2 > 0.0 and (rel > 0.0).any():
        ramp = (a @ vel_xy) * stage_t[None] + 0.5 * recovery_acc_m_s2 * stage_t[None] ** 2
        rel = np.where(rel > 0.0, np.minimum(rel, ramp), rel)
    return rel


def collision_probability(margin_m: F64, sigma_m: F64) -> F64:
    """The probability that the obstacle's true centre is within r_obs of a point whose
    distance along the normal beyond r_obs is margin_m, its spread along the normal sigma_m
    (the linearized model of eq. 4): Phi(-margin / sigma)."""
    return np.asarray(ndtr(-np.asarray(margin_m, float) / np.maximum(sigma_m, SIGMA_FLOOR_M)))


def row_delta_for_collision_risk(p_collision: F64, sigma_m: F64, r_safe_m: float) -> F64:
    """Risk allocation: the row delta at which a plan on the boundary collides (the true
    obstacle within r_obs, not r_obs + r_safe) with probability p_collision per step:
        P(collision) = 1 - Phi(Phi^-1(1 - delta) + r_safe / sigma)
    so delta = 1 - Phi(Phi^-1(1 - p) - r_safe / sigma), clipped to (0, 0.5]."""
    p = np.clip(p_collision, 1e-12, 0.5)
    s = np.maximum(sigma_m, SIGMA_FLOOR_M)
    return np.clip(ndtr(-(-ndtri(p) - r_safe_m / s)), 1e-9, 0.5)


def row_delta_for_back_off(back_off_m: F64, sigma_m: F64) -> F64:
    """The row delta whose back-off Phi^-1(1 - delta) sigma is back_off_m: 1 - Phi(b / sigma)."""
    return np.asarray(ndtr(-np.asarray(back_off_m, float) / np.maximum(sigma_m, SIGMA_FLOOR_M)))


def nearest_distance(points: F64, others: F64) -> F64:
    """Per point (K, 2), the least distance to the others (M, 2)."""
    d = points[:, None, :] - others[None, :, :]
    return np.sqrt(np.min(np.einsum("kmi,kmi->km", d, d), axis=1))


def gap_room(means_xy: F64, radii: F64, sel: NDArray[np.int64], r_safe_m: float, gap_width_m: float) -> F64:
    """Per considered obstacle sel[i], half of what the gap to its nearest neighbour (edge to
    edge) leaves beyond 2 r_safe and gap_width_m: the back-off it may take without closing
    the gap. Negative where the gap is too narrow already."""
    d = means_xy[sel, None, :] - means_xy[None, :, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    dist[np.arange(len(sel)), sel] = np.inf
    j = np.argmin(dist, axis=1)
    gap = dist[np.arange(len(sel)), j] - radii[sel] - radii[j]
    return 0.5 * (gap - 2.0 * r_safe_m - gap_width_m)


def plan_on_rows(a: F64, b_rel: F64, plan_xy: F64, near_stages: int) -> tuple[F64, NDArray[np.bool_], bool]:
    """Where a plan (its horizontal positions at stages 1..N in the QP's frame, (N, 2)) lies on
    its rows: the residuals a' x - b (K, N); the boundary steps (residual < 1 mm: on the row or
    past it); whether any of the first near_stages is within 5 cm of its row (the vehicle is
    held off the reference by an obstacle: the integrators freeze)."""
    resid = np.einsum("knj,nj->kn", a, plan_xy) - b_rel
    return resid, resid < 1e-3, bool((resid[:, :near_stages] < 0.05).any())
