"""The fleet's part of the tick, pure: this vehicle's plan for the others, theirs for the SMPC.

`FleetSide` is fed by the tick policy (policy.py) on the loop's thread: every tick the
vehicle's position (`observe`), every solved step its plan (`solved`), so that its
`TrackingError` (core.fleet.tracking_error) measures how far the vehicle ends up from its own
plans; at `fleet.plan_hz` it says the `VehiclePlan` to publish, with that covariance (its
placement's included) and the procedure's phase. While no SMPC plan is flown but the vehicle
is armed in the air (Hold, landing, a failsafe, shadow) it publishes itself coasting at its
velocity over the horizon, so that the others still keep clear of it. The others' plans (the latest of each,
from io/fleet.py) are predicted at this vehicle's stages with `predict_plans`, its own
tracking error added: obstacles of source "vehicle" for the same rows and risk budget.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.app.config import FleetConfig
from smpc_offboard.app.procedure import Phase
from smpc_offboard.contracts.types import ObstaclePrediction, VehiclePlan, VehicleState
from smpc_offboard.core.fleet.plans import predict_plans
from smpc_offboard.core.fleet.tracking_error import TrackingError

F64 = NDArray[np.float64]

# the procedure's phase, and the vehicle's PX4 mode while the daemon sends nothing, as the plan's phase
_SOLVING = {Phase.FLYING: "flying", Phase.HOLDING: "holding", Phase.SHADOW: "flying", Phase.EXITING: "holding"}
_MODES = {"AUTO.LOITER": "holding", "AUTO.LAND": "landing", "AUTO.RTL": "failsafe"}


def plan_phase(phase: Phase, vehicle_mode: str) -> str:
    """What the plan says the vehicle is doing: the SMPC flying or holding, or, while the daemon
    sends nothing, PX4's Hold or landing, and anything else (POSCTL after leaving OFFBOARD, a
    return, a stale link) a failsafe."""
    if phase in _SOLVING:
        return _SOLVING[phase]
    if phase is Phase.LANDING:
        return "landing"
    return _MODES.get(vehicle_mode, "failsafe")


class FleetSide:
    """This vehicle in the fleet: its tracking error, the plans it publishes, the neighbours'
    predictions it gives the SMPC."""

    def __init__(self, cfg: FleetConfig, vehicle_id: str, n_stages: int, dt_s: float) -> None:
        self.cfg, self.vehicle_id = cfg, vehicle_id
        self.times_s = dt_s * np.arange(n_stages + 1, dtype=float)
        self.error = TrackingError(n_stages, dt_s, cfg.tracking_floor_m2, cfg.placement_sigma_m ** 2,
                                   horizon_s=cfg.tracking_horizon_s, growth_m2_s=cfg.revision_growth_m2_s,
                                   max_variance_m2=cfg.max_variance_m2)
        self._next_plan_t = -math.inf
        self._covs = self.error.covs()
        self.published = 0

    def observe(self, t: float, st: VehicleState) -> None:
        """The vehicle's position now (every tick with a fresh state)."""
        self.error.observe(t, st.pos_enu_m)

    def neighbours(self, plans: Sequence[VehiclePlan], t: float, stage_offsets_s: F64,
                   st: VehicleState) -> list[ObstaclePrediction]:
        """The other vehicles at this vehicle's stages, the relative uncertainty: theirs and ours."""
        if not plans:
            return []
        own = self._covs[1:len(stage_offsets_s) + 1]
        return predict_plans(plans, t, stage_offsets_s, self.cfg.neighbours, own, st.pos_enu_m)

    def solved(self, t: float, positions_enu_m: F64) -> None:
        """A plan the SMPC just solved (stage 0 at t): its stages are checked as their times come."""
        self.error.add_plan(t, positions_enu_m)

    def due(self, t: float) -> bool:
        """Whether a plan is published at this tick (plan_hz, re-phased after a pause)."""
        if t < self._next_plan_t - 1e-9:
            return False
        period = 1.0 / self.cfg.plan_hz
        self._next_plan_t = self._next_plan_t + period if t - self._next_plan_t < period else t + period
        return True

    def plan(self, t: float, positions_enu_m: F64, phase: str) -> VehiclePlan:
        """The plan to publish: the SMPC's positions (N+1, 3) from t with the measured covariance."""
        self._covs = self.error.covs()
        self.published += 1
        n = len(self.times_s)
        return VehiclePlan(self.vehicle_id, t, self.times_s, positions_enu_m[:n], self._covs, self.cfg.vehicle_radius_m,
                           phase, self.cfg.priority)

    def coast(self, t: float, st: VehicleState, phase: str) -> VehiclePlan:
        """The vehicle coasting on at its velocity over the horizon (no SMPC plan flown: Hold,
        landing, a failsafe, shadow), for the others to keep clear of."""
        pos = np.asarray(st.pos_enu_m, float)[None, :] + self.times_s[:, None] * np.asarray(st.vel_enu_m_s, float)
        return self.plan(t, pos, phase)
