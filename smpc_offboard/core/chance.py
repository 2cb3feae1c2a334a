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

from smpc_offboard.core import chance_kernels as ck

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
    lead = np.shape(lengths)
    out = ck.unit_normals(np.asarray(offsets, float).reshape(1, -1, 2), np.asarray(lengths, float).reshape(1, -1))
    return out.reshape(*lead, 2)


def normal_spread(a: F64, covs: F64) -> F64:
    """a^T Sigma a: the obstacle's variance along each normal, (...)."""
    lead = np.shape(a)[:-1]
    out = ck.normal_spread(np.asarray(a, float).reshape(1, -1, 2), np.asarray(covs, float).reshape(1, -1, 2, 2))
    return out.reshape(lead)


def half_space_offsets(a: F64, means: F64, covs: F64, radius_m: float | F64,
                       r_safe_m: float, delta: float | F64, spread: F64 | None = None) -> F64:
    """b_k such that the constraint reads a_k^T x_k >= b_k (world frame).

    a, means: (..., 2); covs: (..., 2, 2); radius_m and delta (a scalar, or per row as
    (K, 1) for one per obstacle) broadcast over the leading axes. spread: normal_spread(a,
    covs) when the caller has it already (the controller's risk allocation needs it too).
    """
    if spread is None:
        spread = normal_spread(a, covs)
    k = back_off_factors(delta)
    lead = np.shape(a)[:-1]
    # element by element: each (obstacle, stage) as an obstacle of one stage
    b, _ = ck.offsets(np.asarray(a, float).reshape(-1, 1, 2), np.asarray(means, float).reshape(-1, 1, 2),
                      np.broadcast_to(np.asarray(radius_m, float), lead).ravel(), float(r_safe_m),
                      np.broadcast_to(np.asarray(k, float), lead).ravel(), np.asarray(spread, float).reshape(-1, 1))
    return b.reshape(lead)


def back_off_factors(delta: float | F64) -> float | F64:
    """Phi^-1(1 - delta), the back-off per sqrt(a' Sigma a): for one delta as
    tightening_factor(delta) sqrt(2), for an array of them (one per obstacle) element-wise."""
    if np.ndim(delta) == 0:
        return tightening_factor(float(delta)) * math.sqrt(2.0)
    return back_off_factor(np.asarray(delta, dtype=float))


def back_off_factor(delta: F64) -> F64:
    """Phi^-1(1 - delta) = sqrt(2) erfinv(1 - 2 delta), delta in (0, 0.5] (clipped there)."""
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
    """`steer_dead_ahead` for K obstacles at once: a, means (K, N, 2), sides (K,). (The angle
    of each normal from the backward direction, positive toward the chosen side, against
    min_angle_rad: chance_kernels.steer_dead_ahead.)"""
    dx, dy = unit_direction(direction_xy)
    return ck.steer_dead_ahead(np.ascontiguousarray(a, float), np.ascontiguousarray(lin_points, float),
                               np.ascontiguousarray(means, float), dx, dy, np.asarray(sides, float), min_angle_rad,
                               math.cos(min_angle_rad), math.sin(min_angle_rad))


def unit_direction(direction_xy: F64) -> tuple[float, float]:
    """The direction of travel as a unit vector (its length floored at 1e-12), in Python's
    arithmetic (math.hypot is not libm's hypot: the rows' bits depend on it)."""
    norm = max(math.hypot(direction_xy[0], direction_xy[1]), 1e-12)
    return float(direction_xy[0]) / norm, float(direction_xy[1]) / norm


def choose_side(rel_xy: F64, direction_xy: F64, previous: float | None, hysteresis_m: float) -> float:
    """Which side (+1 left, -1 right) to pass an obstacle, given the vehicle's position
    relative to the obstacle; keeps the previous choice unless clearly on the other side."""
    prev = np.array([0.0 if previous is None else previous])
    return float(choose_sides(np.asarray(rel_xy, float)[None], direction_xy, prev, hysteresis_m)[0])


def choose_sides(rel_xy: F64, direction_xy: F64, previous: F64, hysteresis_m: float) -> F64:
    """`choose_side` for K obstacles: rel_xy (K, 2), previous (K,) with 0 for no choice yet."""
    dx, dy = unit_direction(direction_xy)
    return ck.choose_sides(np.ascontiguousarray(rel_xy, float), np.array([-dy, dx]), np.asarray(previous, float),
                           float(hysteresis_m))


def violation_rate(x: F64, a: F64, samples: F64, radius_total_m: float) -> float:
    """Fraction of sampled obstacle positions for which x is on the wrong side of the
    half-space a^T (x - p) >= radius_total (the event the chance constraint bounds)."""
    return float(np.mean((x - samples) @ a < radius_total_m))
