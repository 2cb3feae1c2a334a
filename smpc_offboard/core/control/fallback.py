"""When the QP fails: a command that never leaves the vehicle without a safe setpoint.

First the previous plan, shifted to now (its input at this time; the full model: its attitude
one stage on), while it is recent and the failures are few (max_failures); then a braking
hover: decelerate at 1 m/s^2 per m/s, level out, within 15 degrees of tilt. Either goes
through the command shaper like any other command.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.results import Plan
from smpc_offboard.core.model import GRAVITY_M_S2

F64 = NDArray[np.float64]
BRAKE_GAIN_1_S = 1.0             # m/s^2 of deceleration per m/s
BRAKE_TILT_RAD = math.radians(15.0)
BRAKE_ACC_Z_M_S2 = 2.0


def fallback_command(cfg: ControllerConfig, plan: Plan | None, failures: int, t: float, vel_enu_m_s: F64,
                     yaw: float) -> tuple[Literal["shifted", "brake"], F64, float]:
    """(which, the command [phi, theta, a_z] in the yaw frame, the yaw to send it at)."""
    n = cfg.horizon
    if plan is not None and failures < cfg.max_failures and t - plan.t < n * cfg.mpc_dt_s:
        k = int(min(n - 1, round((t - plan.t) / plan.dt_s)))
        u = plan.inputs[k]
        if cfg.model == "attitude":
            return "shifted", np.array([u[0], u[1], u[2]], dtype=float), yaw
        att = plan.attitudes[min(k + 1, n)]   # the full model: the plan's attitude at that stage, its thrust
        return "shifted", np.array([att[0], att[1], u[0] / cfg.params.mass_kg]), yaw + float(att[2])
    acc = -BRAKE_GAIN_1_S * np.asarray(vel_enu_m_s, float)
    c, s, g = math.cos(yaw), math.sin(yaw), GRAVITY_M_S2
    theta = float(np.clip((c * acc[0] + s * acc[1]) / g, -BRAKE_TILT_RAD, BRAKE_TILT_RAD))
    phi = float(np.clip((s * acc[0] - c * acc[1]) / g, -BRAKE_TILT_RAD, BRAKE_TILT_RAD))
    return "brake", np.array([phi, theta, float(np.clip(acc[2], -BRAKE_ACC_Z_M_S2, BRAKE_ACC_Z_M_S2))]), yaw


def hover_plan(t: float, p0: F64, n_stages: int, dt_s: float, nu: int) -> Plan:
    """The plan reported while braking: the vehicle where it is."""
    return Plan(t, dt_s, np.tile(p0, (n_stages + 1, 1)), np.zeros((n_stages + 1, 3)), np.zeros((n_stages, nu)),
                np.zeros((n_stages + 1, 3)))
