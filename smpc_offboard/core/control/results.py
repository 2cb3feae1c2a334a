"""What one control step returns: the setpoint, the plan, the rows and the diagnostics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import Setpoint

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Plan:
    t: float
    dt_s: float
    positions_enu_m: F64   # (N+1, 3), stage 0 = now
    velocities_enu_m_s: F64
    inputs: F64            # (N, nu)
    attitudes: F64         # (N+1, 3): roll, pitch (yaw frame) and yaw off the setpoint's yaw


@dataclass(frozen=True)
class Diagnostics:
    status: str
    ok: bool
    iterations: int
    solve_time_s: float
    fallback: Literal["none", "shifted", "brake"]
    failures: int
    obstacles_considered: int
    obstacle_rows_active: int
    obstacle_slack_max: float
    soft_slack_max: float
    progress_s: float
    yaw_enu_rad: float
    integral: F64
    integral_frozen: bool
    reference_enu_m: F64
    obstacle_ids: tuple[str, ...] = ()
    hard_limit: str = ""     # "speed" | "box" when the hard limits clipped the command, else ""
    risk_spent: float = 0.0  # the ledger: the expected collision steps spent so far
    step_risk: float = 0.0   # risk.mode = flight: the collision probability allocated per boundary step
    speed_scale: float = 1.0  # the mission's clock rate this step (< 1: slowed; the reason below)
    slowed_by: str = ""       # "" | "feed" (a silent obstacle feed) | "risk" (the budget cannot be kept at speed)
    guide: str = ""           # "" | "detour" when the reference follows a guide path around an obstacle


@dataclass(frozen=True)
class ObstacleRows:
    """The obstacle half-spaces of a solved step, world frame: a' p_k >= b per obstacle and
    stage k = 1..N (eq. 8 tightened), and which of them the plan lies on."""

    ids: tuple[str, ...]
    normals: F64              # (n, N, 2)
    offsets_m: F64            # (n, N)
    tight: NDArray[np.bool_]  # (n, N): the plan on the boundary (within 1 mm)
    inside: NDArray[np.bool_]  # (n, N): the plan past it (the obstacle's slack took up the difference)


@dataclass(frozen=True)
class StepResult:
    setpoint: Setpoint
    plan: Plan
    diagnostics: Diagnostics
    rows: ObstacleRows | None = None
