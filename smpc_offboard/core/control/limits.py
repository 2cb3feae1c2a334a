"""Hard limits no input can push through: speed and the environment box, on the command.

The QP keeps speed and the box as soft bounds (slack may take them up when an obstacle
demands it); whatever it or a fallback produced, the command's acceleration is clipped here
so that the velocity stays within
    v_max (speed_margin x bounds.max_vel_m_s): horizontally as a norm (PX4's
    MPC_XY_VEL_MAX is one; `horizontal_speed = "axis"`: per axis, up to sqrt(2) v_max
    diagonally), vertically per axis; and, moving toward a face of the box
    (environment box + box_margin_m), within sqrt(2 a_brake d), d the distance to that face:
a command that would carry the velocity past that within the control step gets the
acceleration (v_allowed - v) / lookahead instead, which brakes a vehicle already past its
limits and holds one at them; it never sprints. A flight inside its limits is untouched.
The tilt and thrust caps are the command shaper's (shaping.py), applied after this. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.tomlconf import spec

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class HardLimits:
    enabled: bool = spec(True, doc="false: only the QP's soft bounds (tests of the QP alone)")
    speed_margin: float = spec(1.1, ge=1.0, le=3.0, doc="hard speed: this times bounds.max_vel_m_s")
    horizontal_speed: Literal["norm", "axis"] = spec(
        "norm", doc="norm: the horizontal hard speed bounds |v_xy| (PX4's MPC_XY_VEL_MAX); axis: each of v_x, v_y")
    box_margin_m: float = spec(1.0, ge=0.0, doc="hard box: the environment box grown by this")
    brake_acc_m_s2: float = spec(2.0, gt=0.0, le=20.0, doc="deceleration that must stop the vehicle before the box")
    lookahead_s: float = spec(0.5, gt=0.0, le=5.0, doc="time constant of the return to the allowed velocity")


def allowed_velocity(pos: F64, v_max: F64, lo: F64, hi: F64, lim: HardLimits) -> tuple[F64, F64]:
    """Per axis, (lowest, highest) velocity allowed at pos: the speed limit, tightened toward
    each face of the box to the speed that can stop in the distance left, sqrt(2 a_brake d)."""
    v_lo, v_hi = _allowed(pos.tolist(), v_max.tolist(), lo.tolist(), hi.tolist(), lim)
    return np.array(v_lo), np.array(v_hi)


def _allowed(pos: list[float], v_max: list[float], lo: list[float], hi: list[float],
             lim: HardLimits) -> tuple[list[float], list[float]]:
    # per axis in Python floats: three numbers, every control tick (numpy's per-call cost is most of it)
    m, b2 = lim.box_margin_m, 2.0 * lim.brake_acc_m_s2
    v_lo = [-min(v, math.sqrt(b2 * max(p - (l - m), 0.0))) for p, v, l in zip(pos, v_max, lo, strict=True)]
    v_hi = [min(v, math.sqrt(b2 * max(h + m - p, 0.0))) for p, v, h in zip(pos, v_max, hi, strict=True)]
    return v_lo, v_hi


def limit_acceleration(acc: F64, pos: F64, vel: F64, v_max: F64, lo: F64, hi: F64,
                       lim: HardLimits, dt_s: float) -> tuple[F64, str]:
    """The commanded world acceleration; where it would carry the velocity past the allowed
    within dt_s (the control step), (v_allowed - v) / lookahead instead; and why ("speed",
    "box" or "" when untouched)."""
    t = lim.lookahead_s
    norm_hit = False
    if lim.horizontal_speed == "norm":
        acc, norm_hit = _limit_horizontal_norm(acc, vel, float(v_max[0]), t, dt_s)
    v_lo, v_hi = _allowed(pos.tolist(), v_max.tolist(), lo.tolist(), hi.tolist(), lim)
    out, box, hit = acc.tolist(), False, False
    for i, (a, v, l, h, vm) in enumerate(zip(out, vel.tolist(), v_lo, v_hi, v_max.tolist(), strict=True)):
        v_next = v + a * dt_s
        if v_next > h:
            out[i], hit, box = min(a, (h - v) / t), True, box or h < vm
        elif v_next < l:
            out[i], hit, box = max(a, (l - v) / t), True, box or l > -vm
    if not hit:
        return acc, "speed" if norm_hit else ""
    return np.array(out), "box" if box else "speed"


def _limit_horizontal_norm(acc: F64, vel: F64, v_max: float, t: float, dt_s: float) -> tuple[F64, bool]:
    """The acceleration with its horizontal component along the velocity clipped to
    (v_max - |v_xy|) / t where it would carry |v_xy| past v_max within dt_s; the component
    across the velocity (a turn) is kept. Whether it clipped."""
    v_next = vel[:2] + acc[:2] * dt_s
    if math.hypot(v_next[0], v_next[1]) <= v_max:
        return acc, False
    speed = math.hypot(vel[0], vel[1])
    u = vel[:2] / speed if speed > 1e-9 else v_next / math.hypot(v_next[0], v_next[1])
    along = float(acc[:2] @ u)
    allowed = min(along, (v_max - speed) / t)
    if allowed == along:
        return acc, False
    out = acc.copy()
    out[:2] += (allowed - along) * u
    return out, True
