"""The obstacle rows of the QP (paper eq. 4-6): which obstacles, their half-spaces, their offsets.

Each step `ObstacleRows.geometry` takes the predictions and the linearization points: it
keeps the M obstacles of least predicted clearance, chooses the side each is passed on (kept
with hysteresis, so the vehicle does not dither), turns the normals of an obstacle dead ahead
(so the vehicle goes round it instead of braking) and measures each obstacle's spread along
its normals. The risk allocation (risk.py) gives each obstacle its delta; `offsets` then
tightens the rows (eq. 6) and moves them into the QP's frame. State: the sides chosen.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import ObstaclePrediction
from smpc_offboard.core import chance
from smpc_offboard.core.control import rows_kernel
from smpc_offboard.core.control.config import ObstacleConfig
from smpc_offboard.core.control.results import Plan

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RowGeometry:
    """The obstacles considered this step, before their risk (K of the P predicted)."""

    ids: tuple[str, ...]
    selected: NDArray[np.int64]   # (K,) indices into the predictions
    normals: F64                  # (K, N, 2) unit normals a, steered
    means: F64                    # (K, N, 2)
    radii: F64                    # (K,)
    spread: F64                   # (K, N) a' Sigma a, floored
    sigma_obstacle: F64           # (K,) each obstacle's spread along its normals (median over the stages), m
    means_now: F64                # (P, 2) every predicted obstacle's first-stage mean
    radii_all: F64                # (P,)

    @property
    def sigma(self) -> F64:
        return np.sqrt(self.spread)


def stacked_predictions(predictions: Sequence[ObstaclePrediction], n_stages: int) -> tuple[F64, F64, F64]:
    """Means (P, N, 2), covariances (P, N, 2, 2) and radii (P,) over exactly N stages: a
    prediction with fewer stages holds its last, one with more gives its first N."""
    p = len(predictions)
    mu, sig = np.empty((p, n_stages, 2)), np.empty((p, n_stages, 2, 2))
    for i, pr in enumerate(predictions):
        h = slice(None) if pr.stages == n_stages else np.minimum(np.arange(n_stages), pr.stages - 1)
        mu[i], sig[i] = pr.means_enu_m[h], pr.covs_enu_m2[h]
    return mu, sig, np.array([pr.radius_m for pr in predictions])


def linearization_points(cfg: ObstacleConfig, plan: Plan | None, t: float, p0_xy: F64, n_stages: int) -> F64:
    """Horizontal linearization point of each stage k = 1..N (world): the previous plan
    shifted by the time since it was made, or (no recent plan, or linearization = current)
    the vehicle's position now."""
    if cfg.linearization == "current" or plan is None or t - plan.t > 1.0:
        return np.tile(p0_xy, (n_stages, 1))
    shift = max((t - plan.t) / plan.dt_s, 0.0)
    whole, frac = int(shift), shift - int(shift)
    i0 = np.minimum(np.arange(1, n_stages + 1) + whole, n_stages)
    i1 = np.minimum(i0 + 1, n_stages)
    xy = plan.positions_enu_m
    return (1.0 - frac) * xy[i0, :2] + frac * xy[i1, :2]


class ObstacleRows:
    """Builds the obstacle rows step by step; remembers the side each obstacle is passed on."""

    def __init__(self, cfg: ObstacleConfig, max_obstacles: int, n_stages: int) -> None:
        self.cfg, self.max_obstacles, self.n_stages = cfg, max_obstacles, n_stages
        self.min_angle_rad = float(np.radians(cfg.dead_ahead_min_angle_deg))
        self.sides: dict[str, float] = {}

    def reset(self) -> None:
        self.sides = {}

    def geometry(self, predictions: Sequence[ObstaclePrediction], lin: F64, p0_xy: F64,
                 direction_xy: F64) -> RowGeometry:
        cfg = self.cfg
        mu_all, sig_all, rad_all = stacked_predictions(predictions, self.n_stages)
        if cfg.covariance_source == "fixed":
            sig_all[:] = np.asarray(cfg.fixed_covariance_m2)
        d = np.asarray(direction_xy, float) / max(float(np.hypot(*direction_xy)), 1e-12)
        # a vehicle not yet passed is kept on the left (each keeps right, as on a road): two that
        # meet head on pass left to left, and a swap of many turns into a roundabout, not a deadlock
        first_side = -1.0 if cfg.vehicles_keep_right else 0.0
        previous = np.array([self.sides.get(pr.obstacle_id, first_side if pr.source == "vehicle" else 0.0)
                             for pr in predictions])
        # chance.clearances, the ranking, choose_sides, unit_normals, steer_dead_ahead and
        # normal_spread, fused (rows_kernel)
        sel, sides, a, spread, sigma_obs = rows_kernel.geometry(
            np.ascontiguousarray(lin, dtype=float), mu_all, sig_all, rad_all, self.max_obstacles, p0_xy,
            float(d[0]), float(d[1]), previous, cfg.side_hysteresis_m, self.min_angle_rad)
        ids = tuple(predictions[j].obstacle_id for j in sel)
        self.sides = dict(zip(ids, sides.tolist(), strict=True))  # the obstacles considered now; others forgotten
        return RowGeometry(ids, sel, a, mu_all[sel], rad_all[sel], spread, sigma_obs,
                           np.ascontiguousarray(mu_all[:, 0]), rad_all)

    def offsets(self, geo: RowGeometry, deltas: F64, p0_xy: F64, vel_xy: F64,
                stage_t: F64) -> tuple[F64, F64, F64]:
        """Eq. 6 with each obstacle's delta (K,): (the rows' offsets in the QP's frame, the same
        in the world (both as the QP has them, a recovery ramp included), and the collision
        boundary a' mu + r_obs, all (K, N)); chance.half_space_offsets and relative_offsets, fused."""
        z = np.asarray(chance.back_off_factor(np.asarray(deltas, float)), dtype=float)
        return rows_kernel.offsets(geo.normals, geo.means, geo.radii, self.cfg.r_safe_m, z, geo.spread, p0_xy,
                                   vel_xy, np.ascontiguousarray(stage_t, dtype=float), self.cfg.recovery_acc_m_s2)
