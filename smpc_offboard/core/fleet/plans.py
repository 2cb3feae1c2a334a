"""Other vehicles' plans as obstacles of the chance constraints (issue 29).

A neighbour's plan says where it means to be at each stage of its horizon and how sure it is
(its own tracking error, its placement's included). The receiver, at its time t, predicts it
at each of its own stages t + tau_k as it predicts an obstacle: the plan's position at that
time (interpolated, held past the plan's end) as the mean, and as the covariance the plan's
own, plus what the clocks' offset may add (the neighbour's speed times the offset's bound, in
each direction), plus the widening of a stale plan (`stale_growth_m2_s` per second of age
past `fresh_s`, and per second past the plan's end), plus the receiver's own tracking error
at that stage (the two uncertainties of a relative position add). The neighbour's radius is
its own; the rows add the receiver's r_safe, so the radii are summed. A plan older than
`timeout_s` is dropped (a vehicle that stops cooperating is still seen by detectors or
trackers, if any). The predictions are ObstaclePredictions with source "vehicle": the same
rows, the same risk budget (a vehicle-vehicle collision counts against the flight's).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.tomlconf import spec
from smpc_offboard.contracts.types import ObstaclePrediction, VehiclePlan

F64 = NDArray[np.float64]
SOURCE = "vehicle"


@dataclass(frozen=True)
class NeighbourConfig:
    timeout_s: float = spec(1.0, gt=0.0, le=10.0, doc="a plan older than this is dropped")
    fresh_s: float = spec(0.15, ge=0.0, doc="a plan this old is as good as new; older ones widen")
    stale_growth_m2_s: float = spec(1.0, ge=0.0, doc="variance added per second of age past fresh_s, and per "
                                                      "second past the plan's end")
    clock_offset_bound_s: float = spec(0.05, ge=0.0, le=5.0,
                                       doc="the clocks of two vehicles differ by at most this (measured or "
                                           "bounded; NTP/PTP or the GPS time): their times are that uncertain")
    max_neighbours: int = spec(32, ge=0, le=1000, doc="plans kept at most (the nearest)")


def prediction_id(vehicle_id: str) -> str:
    return f"vehicle/{vehicle_id}"


def _fresh(plan: VehiclePlan, t: float, cfg: NeighbourConfig) -> bool:
    age = t - plan.stamp
    return not (age > cfg.timeout_s or age < -cfg.clock_offset_bound_s - cfg.fresh_s)


def predict_plan(plan: VehiclePlan, t: float, stage_offsets_s: F64, cfg: NeighbourConfig,
                 own_covs_m2: F64 | None = None) -> ObstaclePrediction | None:
    """The neighbour at t + each offset, or None when its plan is too old (or from further in
    the future than the clocks' offset allows)."""
    if not _fresh(plan, t, cfg):
        return None
    age = t - plan.stamp
    q = age + np.asarray(stage_offsets_s, dtype=float)            # the plan's own times of our stages
    times, pos = plan.times_s, plan.positions_enu_m[:, :2]
    mean = np.column_stack([np.interp(q, times, pos[:, 0]), np.interp(q, times, pos[:, 1])])
    i = np.clip(np.searchsorted(times, q, side="right") - 1, 0, len(times) - 2)
    w = np.clip((q - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)[:, None, None]
    cov = (1.0 - w) * plan.covs_enu_m2[i] + w * plan.covs_enu_m2[i + 1]
    speed = np.hypot(*((pos[i + 1] - pos[i]) / (times[i + 1] - times[i])[:, None]).T)
    past_end = np.maximum(q - times[-1], 0.0)
    grow = (speed * cfg.clock_offset_bound_s) ** 2 + cfg.stale_growth_m2_s * (max(age - cfg.fresh_s, 0.0) + past_end)
    cov = cov + grow[:, None, None] * np.eye(2)
    if own_covs_m2 is not None:
        cov = cov + own_covs_m2
    return ObstaclePrediction(prediction_id(plan.vehicle_id), plan.radius_m, mean, cov, source=SOURCE)


def predict_batch(plans: Sequence[VehiclePlan], t: float, stage_offsets_s: F64, cfg: NeighbourConfig,
                  own_covs_m2: F64 | None = None) -> list[ObstaclePrediction]:
    """predict_plan of fresh plans that share one stage-time grid, all at once (the tick's
    form with many neighbours; tested against predict_plan, its specification)."""
    times = plans[0].times_s
    age = np.array([t - pl.stamp for pl in plans])                          # (K,)
    q = age[:, None] + np.asarray(stage_offsets_s, dtype=float)[None, :]    # (K, N)
    pos = np.stack([pl.positions_enu_m[:, :2] for pl in plans])             # (K, S, 2)
    covs = np.stack([pl.covs_enu_m2 for pl in plans])                       # (K, S, 2, 2)
    i = np.clip(np.searchsorted(times, q, side="right") - 1, 0, len(times) - 2)
    dt = times[i + 1] - times[i]
    w = np.clip((q - times[i]) / dt, 0.0, 1.0)
    k = np.arange(len(plans))[:, None]
    p_i, p_j = pos[k, i], pos[k, i + 1]                                     # (K, N, 2)
    mean = (1.0 - w)[..., None] * p_i + w[..., None] * p_j
    cov = (1.0 - w)[..., None, None] * covs[k, i] + w[..., None, None] * covs[k, i + 1]
    speed = np.hypot(*np.moveaxis((p_j - p_i) / dt[..., None], -1, 0))
    past_end = np.maximum(q - times[-1], 0.0)
    grow = (speed * cfg.clock_offset_bound_s) ** 2 + cfg.stale_growth_m2_s * (
        np.maximum(age - cfg.fresh_s, 0.0)[:, None] + past_end)
    cov = cov + grow[..., None, None] * np.eye(2)
    if own_covs_m2 is not None:
        cov = cov + own_covs_m2
    return [ObstaclePrediction(prediction_id(pl.vehicle_id), pl.radius_m, mean[j], cov[j], source=SOURCE)
            for j, pl in enumerate(plans)]


def predict_plans(plans: Sequence[VehiclePlan], t: float, stage_offsets_s: F64, cfg: NeighbourConfig,
                  own_covs_m2: F64 | None = None, own_pos_enu_m: F64 | None = None) -> list[ObstaclePrediction]:
    """Each fresh plan predicted (those on one stage-time grid at once, any other by
    predict_plan), the stale ones left out, the nearest max_neighbours kept."""
    fresh = [pl for pl in plans if _fresh(pl, t, cfg)]
    same = [pl for pl in fresh if np.array_equal(pl.times_s, fresh[0].times_s)] if len(fresh) > 1 else []
    done = {id(pl): p for pl, p in zip(same, predict_batch(same, t, stage_offsets_s, cfg, own_covs_m2))} \
        if same else {}
    each = (done[id(pl)] if id(pl) in done else predict_plan(pl, t, stage_offsets_s, cfg, own_covs_m2)
            for pl in fresh)
    out = [p for p in each if p is not None]
    if own_pos_enu_m is not None and len(out) > cfg.max_neighbours:
        d = [float(np.min(np.hypot(*(p.means_enu_m - own_pos_enu_m[:2]).T)) - p.radius_m) for p in out]
        out = [out[i] for i in np.argsort(d, kind="stable")[:cfg.max_neighbours]]
    return out[:cfg.max_neighbours]
