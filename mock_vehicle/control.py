"""PX4's multicopter controllers below the autopilot's modes, as the mock flies them: the
position hold (to an attitude and a collective thrust), the attitude P (AttitudeControl), the
body-rate PID and the mixer. Gains come from the parameters by PX4's names, read again after
every write; the per-step arithmetic is in kernels. World ENU, body FLU."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from . import frames as fr
from . import kernels
from .params import ParamTable
from .plant import Airframe, G

F64 = NDArray[np.float64]
MAX_TILT_RAD = math.radians(35.0)  # the position hold's tilt limit


class FlightControl:
    """The controllers and their state: the rate loop's integrators and last rates, the
    gains derived from the parameters, the mixer's constants derived from the airframe."""

    def __init__(self, af: Airframe, params: ParamTable) -> None:
        self.af = af
        self.params = params
        self.rate_int = np.zeros(3)    # the rate PID's integrators (normalized torque)
        self.prev_rates = np.zeros(3)  # the body rates at the last step (D term)
        self._gains_at = -1            # params.version of _gains
        self._gains: tuple[F64, F64, F64] = (np.zeros(3), np.zeros(3), np.zeros((3, 3)))
        fmax = af.rotor_max_thrust_n
        arm_m = float(np.max(np.abs(af.rotor_pos_flu_m)))
        lever = math.sqrt(2.0) if af.layout == "x" else 1.0
        # the torques (N m) a normalized torque of 1 means, and the allocation inverted once
        self.m_max = np.array([fmax * arm_m * lever, fmax * arm_m * lever, 4 * fmax * af.yaw_moment_coefficient_m])
        self.e_inv = np.ascontiguousarray(np.linalg.pinv(af.effectiveness()), dtype=np.float64)

    def reset_integrators(self) -> None:
        self.rate_int[:] = 0.0

    def position_hold(self, pos_enu_m: F64, vel_enu_m_s: F64, target_enu_m: F64, vel_ff_enu_m_s: F64,
                      yaw_rad: float) -> tuple[F64, float]:
        """(attitude setpoint q_enu_flu, normalized thrust) towards a target: P on position to a
        velocity (limited by MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP), P on velocity to an
        acceleration, tilted at most 35 deg, heading yaw_rad."""
        vmax = float(self.params["MPC_XY_VEL_MAX"])
        v_sp = np.clip(0.95 * (target_enu_m - pos_enu_m), -vmax, vmax) + vel_ff_enu_m_s
        v_sp[2] = np.clip(v_sp[2], -1.5, float(self.params["MPC_Z_VEL_MAX_UP"]))
        acc = 1.8 * (v_sp - vel_enu_m_s)
        acc[:2] = np.clip(acc[:2], -4.0, 4.0)
        acc[2] = np.clip(acc[2], -3.0, 4.0)
        f = acc + np.array([0.0, 0.0, G])
        zb = f / np.linalg.norm(f)
        if np.arccos(np.clip(zb[2], -1, 1)) > MAX_TILT_RAD:
            h = zb[:2] / max(np.linalg.norm(zb[:2]), 1e-9)
            zb = np.array([*(math.sin(MAX_TILT_RAD) * h), math.cos(MAX_TILT_RAD)])
        yb = fr.cross3(zb, np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]))
        yb /= np.linalg.norm(yb)
        xb = fr.cross3(yb, zb)
        q = fr.dcm_to_quat(np.column_stack([xb, yb, zb]))
        thrust = float(self.params["MPC_THR_HOVER"]) * float(f @ zb) / G
        return q, float(np.clip(thrust, 0.0, 1.0))

    def gains(self) -> tuple[F64, F64, F64]:
        """The attitude P gains, the rate limits (rad/s) and the rate PID gains (rows roll,
        pitch, yaw of P, I, D), from the parameters as they are now."""
        pr = self.params
        if self._gains_at != pr.version:
            axes = ("ROLL", "PITCH", "YAW")
            self._gains = (np.array([float(pr[f"MC_{a}_P"]) for a in axes]),
                           np.array([math.radians(float(pr[f"MC_{a}RATE_MAX"])) for a in axes]),
                           np.array([[float(pr[f"MC_{a}RATE_{term}"]) for term in "PID"] for a in axes]))
            self._gains_at = pr.version
        return self._gains

    def attitude_rates(self, q_enu_flu: F64, q_sp_enu_flu: F64) -> F64:
        """PX4's AttitudeControl: the body-rate setpoint (FLU, rad/s), tilt first, the yaw
        weighted by MC_YAW_WEIGHT (kernels.attitude_rates)."""
        p_gains, limits, _ = self.gains()
        return kernels.attitude_rates(np.asarray(q_enu_flu, float), np.asarray(q_sp_enu_flu, float),
                                      float(self.params["MC_YAW_WEIGHT"]), p_gains, limits)

    def rate_torques(self, rates_flu_rad_s: F64, rate_sp_flu_rad_s: F64, dt: float, integrate: bool) -> F64:
        """The body-rate PID's normalized torques (kernels.rate_pid); the integrators run only
        when `integrate` (PX4 freezes them on the ground)."""
        return kernels.rate_pid(np.asarray(rates_flu_rad_s, float), np.asarray(rate_sp_flu_rad_s, float), float(dt),
                                integrate, self.gains()[2], self.rate_int, self.prev_rates)

    def mix(self, thrust: float, torque: F64) -> F64:
        """Normalized collective and torques -> rotor commands, roll and pitch ahead of yaw
        (kernels.mix)."""
        af = self.af
        return kernels.mix(float(thrust), torque, self.m_max, self.e_inv, float(af.rotor_min_thrust_n),
                           float(af.rotor_max_thrust_n), float(af.thrust_model_factor))
