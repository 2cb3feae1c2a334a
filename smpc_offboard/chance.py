"""Linearized chance constraints for cylindrical obstacles (paper eq. 4-6), plain functions.

For obstacle mean mu_k and covariance Sigma_k at stage k, linearized at a point pbar_k,
a = (pbar_k - mu_k) / |pbar_k - mu_k| and the deterministic constraint on the drone's
horizontal position x_k is

    a^T (x_k - mu_k) >= r_obs + r_safe + erfinv(1 - 2 delta) sqrt(2 a^T Sigma_k a)

so that the obstacle's true position falls on the drone's side of the tangent half-space
with probability 1 - delta.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.special import erfinv, ndtr, ndtri

F64 = NDArray[np.float64]


def tightening_factor(delta: float) -> float:
    """erfinv(1 - 2 delta): the back-off per sqrt(2 a^T Sigma a). delta in (0, 0.5]."""
    if not 0.0 < delta <= 0.5:
        raise ValueError(f"delta must be in (0, 0.5], got {delta}")
    return float(erfinv(1.0 - 2.0 * delta))


def normals(lin_points: F64, means: F64) -> F64:
    """Unit normals a_k = (pbar_k - mu_k)/|.| for arrays (..., 2); a safe default when equal."""
    d = lin_points - means
    return unit_normals(d, np.hypot(d[..., 0], d[..., 1]))


def unit_normals(offsets: F64, lengths: F64) -> F64:
    """`normals` from offsets pbar - mu (..., 2) and their lengths (...), when the caller has
    them already (the controller ranks obstacles by them)."""
    out = offsets / np.maximum(lengths, 1e-12)[..., None]
    degenerate = lengths <= 1e-9
    if degenerate.any():
        out[degenerate] = (0.0, 1.0)
    return out


def normal_spread(a: F64, covs: F64) -> F64:
    """a^T Sigma a: the obstacle's variance along each normal, (...)."""
    ax, ay = a[..., 0], a[..., 1]
    return ax * ax * covs[..., 0, 0] + ax * ay * (covs[..., 0, 1] + covs[..., 1, 0]) + ay * ay * covs[..., 1, 1]


def half_space_offsets(a: F64, means: F64, covs: F64, radius_m: float | F64,
                       r_safe_m: float, delta: float | F64, spread: F64 | None = None) -> F64:
    """b_k such that the constraint reads a_k^T x_k >= b_k (world frame).

    a, means: (..., 2); covs: (..., 2, 2); radius_m and delta (a scalar, or per row as
    (K, 1) for one per obstacle) broadcast over the leading axes. spread: normal_spread(a,
    covs) when the caller has it already (the controller's risk allocation needs it too).
    """
    if spread is None:
        spread = normal_spread(a, covs)
    k: float | F64 = (tightening_factor(float(delta)) * math.sqrt(2.0) if np.ndim(delta) == 0
                      else _z(np.asarray(delta, dtype=float)))
    back_off = k * np.sqrt(np.maximum(spread, 0.0))
    return a[..., 0] * means[..., 0] + a[..., 1] * means[..., 1] + (radius_m + r_safe_m) + back_off


def _z(delta: F64) -> F64:
    """Phi^-1(1 - delta) = sqrt(2) erfinv(1 - 2 delta), delta in (0, 0.5]."""
    return np.sqrt(2.0) * erfinv(1.0 - 2.0 * np.minimum(np.maximum(delta, 1e-12), 0.5))


def row_delta_for_collision_risk(p_collision: F64, sigma_m: F64, r_safe_m: float) -> F64:
    """Risk allocation: the per-row delta at which a plan on the boundary collides (the true
    obstacle within r_obs, not r_obs + r_safe) with probability p_collision per stage:
        P(collision) = 1 - Phi(Phi^-1(1 - delta) + r_safe / sigma)
    so delta = 1 - Phi(Phi^-1(1 - p) - r_safe / sigma), clipped to (0, 0.5]."""
    p = np.minimum(np.maximum(np.asarray(p_collision, dtype=float), 1e-12), 0.5)
    s = np.maximum(np.asarray(sigma_m, dtype=float), 1e-6)
    # scipy.special's ufuncs (scipy.stats.norm costs ~0.5 ms a call in the control step):
    # Phi^-1(1 - p) = -ndtri(p), 1 - Phi(x) = ndtr(-x)
    return np.minimum(np.maximum(ndtr(-(-ndtri(p) - r_safe_m / s)), 1e-9), 0.5)


def row_delta_for_back_off(back_off_m: F64, sigma_m: F64) -> F64:
    """The per-row delta whose back-off Phi^-1(1 - delta) sigma is back_off_m: 1 - Phi(b / sigma)."""
    return np.asarray(ndtr(-np.asarray(back_off_m, dtype=float) / np.maximum(np.asarray(sigma_m, dtype=float), 1e-6)))


def collision_probability(margin_m: F64, sigma_m: F64) -> F64:
    """The probability that the obstacle's true centre is within r_obs of a point whose
    distance along the normal beyond r_obs is margin_m, the obstacle's spread along it
    sigma_m (the linearized model of eq. 4): Phi(-margin / sigma)."""
    return np.asarray(ndtr(-np.asarray(margin_m, dtype=float) / np.maximum(np.asarray(sigma_m, dtype=float), 1e-6)))


def steer_dead_ahead(a: F64, lin_points: F64, means: F64, direction_xy: F64, side: float,
                     min_angle_rad: float) -> F64:
    """Turn normals of an obstacle ahead so the vehicle goes round it on `side`.

    An obstacle straight ahead gives a normal against the direction of travel, a wall the
    vehicle would brake at. For stages where the obstacle lies ahead of the linearization
    point, the normal is rotated toward the chosen side (+1 left, -1 right of travel) until
    it makes at least min_angle_rad with the backward direction.
    """
    return steer_dead_ahead_many(a[None], lin_points, means[None], direction_xy, np.array([side]),
                                 min_angle_rad)[0]


def steer_dead_ahead_many(a: F64, lin_points: F64, means: F64, direction_xy: F64, sides: F64,
                          min_angle_rad: float) -> F64:
    """`steer_dead_ahead` for K obstacles at once: a, means (K, N, 2), sides (K,)."""
    norm = max(math.hypot(direction_xy[0], direction_xy[1]), 1e-12)
    dx, dy = float(direction_xy[0]) / norm, float(direction_xy[1]) / norm
    ahead = (lin_points - means) @ np.array([dx, dy]) < 0.0
    if not ahead.any():
        return a
    # angle of the normal from the backward direction, positive toward the chosen side
    frame = np.array([[-dx, -dy], [-dy, dx]]).T                      # columns: back, left
    along = a @ frame                                                 # (K, N, 2)
    alpha = np.arctan2(sides[:, None] * along[..., 1], along[..., 0])
    fix = ahead & (alpha < min_angle_rad)
    if not fix.any():
        return a
    c, s = math.cos(min_angle_rad), math.sin(min_angle_rad)
    turned = c * np.array([-dx, -dy]) + s * sides[:, None, None] * np.array([-dy, dx])   # (K, 1, 2)
    return np.where(fix[..., None], turned, a)


def choose_side(rel_xy: F64, direction_xy: F64, previous: float | None, hysteresis_m: float) -> float:
    """Which side (+1 left, -1 right) to pass an obstacle, given the vehicle's position
    relative to the obstacle; keeps the previous choice unless clearly on the other side."""
    prev = np.array([0.0 if previous is None else previous])
    return float(choose_sides(np.asarray(rel_xy, float)[None], direction_xy, prev, hysteresis_m)[0])


def choose_sides(rel_xy: F64, direction_xy: F64, previous: F64, hysteresis_m: float) -> F64:
    """`choose_side` for K obstacles: rel_xy (K, 2), previous (K,) with 0 for no choice yet."""
    norm = max(math.hypot(direction_xy[0], direction_xy[1]), 1e-12)
    lateral = rel_xy @ np.array([-direction_xy[1] / norm, direction_xy[0] / norm])
    fresh = np.where(lateral >= 0.0, 1.0, -1.0)
    flip = lateral * previous < -hysteresis_m
    return np.where(previous == 0.0, fresh, np.where(flip, -previous, previous))


def violation_rate(x: F64, a: F64, samples: F64, radius_total_m: float) -> float:
    """Fraction of sampled obstacle positions for which x is on the wrong side of the
    half-space a^T (x - p) >= radius_total (the event the chance constraint bounds)."""
    return float(np.mean((x - samples) @ a < radius_total_m))
