"""The controller's configuration: `[controller]` and its tables, one per part.

`[controller.reference]` the mission's reference (progress, yaw, integrators, cross-track
clamp); `[controller.obstacles]` the obstacle rows (eq. 4-6: r_safe, the covariance, where the
half-spaces are linearized, the side of an obstacle dead ahead); `[controller.risk]` how the
risk is allocated to the rows (per stage, per obstacle, per flight); the rest is the QP
(model, horizon, weights, bounds, solver) and the command's limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from smpc_offboard.contracts.tomlconf import ConfigError, spec
from smpc_offboard.core.control.guide import GuideConfig
from smpc_offboard.core.control.limits import HardLimits
from smpc_offboard.core.model import QuadParams
from smpc_offboard.core.qp import QpBounds, QpWeights, resolve_blocks


@dataclass(frozen=True)
class ReferenceConfig:
    lead_s: float = spec(1.0, gt=0.0, doc="the reference leads the vehicle's projection on the path by at most this")
    cross_track_max_m: float = spec(
        1.0, ge=0.0, doc="each stage's reference at most this far across the path from the vehicle (0: off): "
                         "a detour's way back is pulled by this, not by the whole detour, which made the plan "
                         "sprint around the obstacle to get back")
    slow_within_s: float = spec(
        1.0, ge=0.0, doc="the mission's clock slows where the nearest obstacle's edge (beyond r_safe and one sigma) "
                         "is less than this far ahead at the vehicle's speed: a pass at speed leaves no time for "
                         "what its prediction missed (0: off)")
    slow_floor: float = spec(0.7, gt=0.0, le=1.0, doc="the least of that slowing: a share of the mission's speed")
    vehicle_slow_within_s: float = spec(
        2.0, ge=0.0, le=10.0,
        doc="the same slowing near another vehicle (its plan now), with its own window (0: off): vehicles that "
            "meet at speed in a crowd leave each other no room (docs/fleet.md)")
    vehicle_slow_floor: float = spec(0.3, gt=0.0, le=1.0, doc="the least of the slowing near other vehicles")
    yaw_policy: Literal["path", "fixed"] = spec("path", doc="path: face the direction of travel")
    yaw_enu_rad: float = spec(0.0, doc="yaw_policy = fixed")
    yaw_rate_limit_rad_s: float = spec(1.0, gt=0.0)
    integral_limit: float = spec(3.0, ge=0.0, doc="clamp of each integrator (eq. 8), m s")
    integral_freeze_distance_m: float = spec(1.5, gt=0.0, doc="freeze the integrators beyond this from the reference")


@dataclass(frozen=True)
class ObstacleConfig:
    r_safe_m: float = spec(0.5, ge=0.0, doc="the drone's radius, added to each obstacle's")
    covariance_source: Literal["predictions", "fixed"] = spec(
        "predictions", doc="the tracker's covariances, or fixed_covariance_m2 for every obstacle (the paper's sweeps)")
    fixed_covariance_m2: tuple[tuple[float, float], tuple[float, float]] = spec(
        ((1.0, 0.0), (0.0, 1.0)), doc="used when covariance_source = fixed")
    linearization: Literal["plan", "current", "converged"] = spec(
        "plan", doc="half-space point: previous plan shifted (plan), current position (the paper's), or "
                    "converged: re-linearized at each new plan within the step until it moves less than "
                    "scp_tolerance_m (sequential convex programming)")
    scp_max_iterations: int = spec(8, ge=1, le=50, doc="linearization = converged: re-solves per step at most")
    scp_tolerance_m: float = spec(0.05, gt=0.0, doc="linearization = converged: plan movement that ends it")
    dead_ahead_min_angle_deg: float = spec(
        35.0, ge=0.0, lt=90.0, doc="an obstacle ahead: its normals turned at least this far from straight back")
    side_hysteresis_m: float = spec(1.0, ge=0.0, doc="the side to pass on changes only this far on the other side")
    vehicles_keep_right: bool = spec(
        True, doc="another vehicle (a neighbour's plan) is first passed keeping right (it on the left), then with "
                  "the hysteresis of any obstacle: head-on pairs pass left to left, a swap becomes a roundabout")
    recovery_acc_m_s2: float = spec(
        0.0, ge=0.0, le=20.0,
        doc="a row the vehicle is already past asks the plan to leave it at this acceleration along the normal "
            "from its velocity now, instead of at once; 0: at once")

    def __post_init__(self) -> None:
        c = np.asarray(self.fixed_covariance_m2)
        if not np.allclose(c, c.T) or np.min(np.linalg.eigvalsh(c)) < 0:
            raise ConfigError([("fixed_covariance_m2", "must be symmetric PSD")])


@dataclass(frozen=True)
class RiskConfig:
    mode: Literal["stage", "obstacle", "flight"] = spec(
        "flight", doc="flight (default): per_flight, the expected collision steps of the whole flight, allocated "
                      "over the boundary steps of the obstacles met and still to pass; obstacle: per_obstacle, the "
                      "probability of a collision step per obstacle passed; stage: delta for every row (the paper's)")
    delta: float = spec(0.05, gt=0.0, le=0.5,
                        doc="allowed violation probability per row (paper: 0.05-0.35); in the budget modes, its cap")
    per_obstacle: float = spec(0.01, gt=0.0, le=1.0, doc="mode = obstacle: the budget of each obstacle passed")
    per_flight: float = spec(0.01, gt=0.0, le=10.0, doc="mode = flight: expected collision steps (10 Hz) of the flight")
    reserve: float = spec(
        0.5, ge=0.0, lt=1.0,
        doc="mode = flight: the share of the budget held back from the plan for what its model misses (the "
            "tracker's covariance is an estimate, the plan lags a tightening)")
    corridor_m: float = spec(
        3.0, ge=0.0, doc="mode = flight: an obstacle whose edge is this near the path is one to pass")
    initial_boundary_s: float = spec(
        1.0, gt=0.0, doc="mode = obstacle: the time on an obstacle's boundary assumed before the plan shows it")
    flight_encounter_s: float = spec(
        3.0, gt=0.0, doc="mode = flight: the time on the boundary of each obstacle to pass assumed before the plan "
                         "shows it")
    gap_width_m: float = spec(
        2.0, ge=0.0,
        doc="mode = flight: where two obstacles leave a gap, each backs off at most so much that a strip this wide "
            "stays between them (with r_safe); the share of the budget rises there, and the ledger shows it; 0: never")
    gap_delta_max: float = spec(
        0.002, gt=0.0, le=0.5,
        doc="mode = flight: the most a gap may raise a row's delta; a gap that needs more is too narrow for the "
            "budget and stays closed (the guide goes round it, or waits and holds)")


@dataclass(frozen=True)
class ControllerConfig:
    model: Literal["attitude", "full"] = spec("attitude", doc="prediction model")
    params: QuadParams = spec(QuadParams(), doc="the vehicle the controller believes")
    roll_time_constant_s: float = spec(0.2, gt=0.0, doc="attitude-loop lag (mock roll step: 63 % at 0.22 s)")
    pitch_time_constant_s: float = spec(0.2, gt=0.0)
    mpc_dt_s: float = spec(0.1, gt=0.0, le=1.0, doc="MPC step")
    horizon: int = spec(30, ge=2, le=200, doc="N stages")
    max_obstacles: int = spec(10, ge=0, le=100, doc="M obstacle slots in the QP")
    input_blocks: tuple[int, ...] = spec(
        (1, 1, 2, 3, 5, 8, 10), ge=1,
        doc="move blocking: stages per held input, near to far, fitted to the horizon; [] = an input per stage")
    hover_thrust_normalized: float = spec(0.5, gt=0.05, lt=0.95, doc="normalized hover thrust (MPC_THR_HOVER)")
    bounds_min_enu_m: tuple[float, float, float] = spec((-1e4, -1e4, 0.0), doc="the environment box (soft)")
    bounds_max_enu_m: tuple[float, float, float] = spec((1e4, 1e4, 120.0))
    altitude_floor_m: float = spec(1.0, ge=0.0)
    full_setpoint_lead_s: float = spec(0.2, ge=0.0, le=1.0,
                                       doc="full model: send the attitude planned this far ahead (the autopilot's lag)")
    solver: Literal["auto", "daqp", "osqp", "clarabel"] = spec(
        "auto", doc="auto: daqp (condensed) up to 120 decision inputs (blocks x nu), osqp (sparse) beyond")
    solver_eps: float = spec(1e-3, gt=0.0, le=1e-1)
    max_failures: int = spec(5, ge=1, doc="consecutive failures before braking hover")
    reference: ReferenceConfig = spec(ReferenceConfig())
    guide: GuideConfig = spec(GuideConfig(), doc="the guide path around the predicted obstacles (guide.py)")
    obstacles: ObstacleConfig = spec(ObstacleConfig())
    risk: RiskConfig = spec(RiskConfig())
    weights: QpWeights = spec(QpWeights())
    bounds: QpBounds = spec(QpBounds())
    hard_limits: HardLimits = spec(HardLimits(), doc="speed and box limits on the command itself")


DENSE_MAX_INPUTS = 120  # condensed QP wins below this many decision inputs (after blocking), sparse above


def resolve_solver(cfg: ControllerConfig) -> str:
    if cfg.solver != "auto":
        return cfg.solver
    nu = 3 if cfg.model == "attitude" else 4
    return "daqp" if len(resolve_blocks(cfg.input_blocks, cfg.horizon)) * nu <= DENSE_MAX_INPUTS else "osqp"
