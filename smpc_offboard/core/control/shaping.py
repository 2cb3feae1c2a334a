"""Commands an airframe can follow, whatever produced them (the QP, a fallback, the full model).

A command is (roll, pitch, vertical acceleration) in the yaw-aligned frame at a yaw. It goes
through, in order: the hard speed and box limits (limits.py: its acceleration clipped, in the
small-angle map of eq. 3 linearized at the yaw); the tilt polygon inscribed in the tilt cone;
each axis changed from the last command by at most its rate over the tick; the thrust cap at
that tilt. Then eq. (1) gives the collective thrust, in newtons and normalized (MPC_THR_HOVER).
The QP's attitude model satisfies all of this by construction (qp.command_rows); shaping
makes it true of every setpoint. State: the last command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import Setpoint
from smpc_offboard.core.control import limits
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.reference import clamp
from smpc_offboard.core.frames import quat_zxy
from smpc_offboard.core.model import GRAVITY_M_S2
from smpc_offboard.core.qp import tilt_polygon_normals

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TickMotion:
    """What the shaper needs of the tick: the vehicle now (world) and the time since the last command."""

    pos_enu_m: F64
    vel_enu_m_s: F64
    dt_s: float


class CommandShaper:
    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        b = cfg.bounds
        self.tilt_normals = [tuple(n) for n in tilt_polygon_normals(b.tilt_polygon_sides).tolist()]  # over (phi, theta)
        self.tilt_apothem = b.max_tilt_rad * math.cos(math.pi / b.tilt_polygon_sides)
        vb = b.max_vel_m_s
        self.hard_v_max = cfg.hard_limits.speed_margin * np.array([vb[0], vb[0], vb[1]])
        self.box_lo, self.box_hi = np.asarray(cfg.bounds_min_enu_m, float), np.asarray(cfg.bounds_max_enu_m, float)
        self.acc_cap_m_s2 = b.max_thrust_normalized * GRAVITY_M_S2 / cfg.hover_thrust_normalized
        self.last: F64 | None = None   # the last command [phi, theta, a_z] after shaping

    def reset(self) -> None:
        self.last = None

    def begin(self, phi_now: float, theta_now: float) -> F64:
        """The command the next one changes from: the last, or at the start the attitude flown
        (level thrust), brought inside the bounds so that the QP's first input has room."""
        if self.last is None:
            self.last = np.array([clamp(phi_now, -1.0, 1.0), clamp(theta_now, -1.0, 1.0), 0.0])
        return self.shape(self.last, math.inf)

    def shape(self, cmd: F64, dt_s: float) -> F64:
        """Tilt polygon, rate limits over dt_s (none for an infinite dt) and the thrust cap."""
        b = self.cfg.bounds
        phi, theta, a_z = float(cmd[0]), float(cmd[1]), float(cmd[2])
        prev = self.last
        if prev is not None and math.isfinite(dt_s):
            st = b.max_tilt_rate_rad_s * dt_s + 1e-9
            phi = clamp(phi, prev[0] - st, prev[0] + st)
            theta = clamp(theta, prev[1] - st, prev[1] + st)
            sa = b.max_acc_z_rate_m_s3 * dt_s + 1e-9
            a_z = clamp(a_z, prev[2] - sa, prev[2] + sa)
        gauge = max(n0 * phi + n1 * theta for n0, n1 in self.tilt_normals) / self.tilt_apothem
        if gauge > 1.0:  # radially back onto the polygon
            phi, theta = phi / gauge, theta / gauge
        lo = b.acc_z_range_m_s2[0]
        a_z = clamp(a_z, lo, max(lo, self.acc_cap_m_s2 * math.cos(phi) * math.cos(theta) - GRAVITY_M_S2))
        return np.array([phi, theta, a_z])

    def hard_limit(self, cmd: F64, yaw: float, motion: TickMotion) -> tuple[F64, str]:
        """The command with its acceleration clipped to the hard speed and box limits, and why
        ("" when untouched)."""
        lim = self.cfg.hard_limits
        if not lim.enabled:
            return cmd, ""
        phi, theta, a_z = float(cmd[0]), float(cmd[1]), float(cmd[2])
        g, c, s = GRAVITY_M_S2, math.cos(yaw), math.sin(yaw)
        drag = self.cfg.params.drag_coefficient / self.cfg.params.mass_kg
        vel = motion.vel_enu_m_s
        acc = np.array([g * (s * phi + c * theta), g * (s * theta - c * phi), a_z]) - drag * vel
        out, why = limits.limit_acceleration(acc, motion.pos_enu_m, vel, self.hard_v_max, self.box_lo, self.box_hi,
                                             lim, max(motion.dt_s, 1e-3))
        if not why:
            return cmd, ""
        need = out + drag * vel
        return np.array([(s * need[0] - c * need[1]) / g, (c * need[0] + s * need[1]) / g, float(out[2])]), why

    def setpoint(self, cmd: F64, yaw: float, motion: TickMotion,
                 rates_flu_rad_s: F64 | None = None) -> tuple[Setpoint, str]:
        """The setpoint of a command (hard limits, then shaping), remembered as the last one;
        and the hard limit's reason."""
        limited, why = self.hard_limit(cmd, yaw, motion)
        out = self.shape(limited, motion.dt_s)
        self.last = out
        phi, theta, a_z = float(out[0]), float(out[1]), float(out[2])
        p = self.cfg.params
        # eq. (1): the collective thrust that gives vertical acceleration a_z at this tilt
        thrust_n = clamp(p.mass_kg * (GRAVITY_M_S2 + a_z) / max(math.cos(phi) * math.cos(theta), 0.5),
                         0.0, p.max_thrust_n)
        norm = clamp(self.cfg.hover_thrust_normalized * thrust_n / p.hover_thrust_n, 0.0,
                     self.cfg.bounds.max_thrust_normalized)
        return Setpoint(quat_zxy(phi, theta, yaw), thrust_n, norm, rates_flu_rad_s), why
