"""The true vehicle: the paper's rigid-body dynamics (eq. 1-2), four lagged rotors, drag,
ground contact, gusts. World ENU, body FLU, SI units. Fixed-step RK4 (compiled:
mock_vehicle.kernels); no clock.

State: position p, velocity v (world), attitude quaternion q (FLU body in ENU, w first),
body rates w (FLU), rotor thrusts F (4). The attitude is integrated as a quaternion (no
gimbal lock); `eq3_euler_rhs` keeps the paper's Z-X-Y Euler form for comparison.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.scenario import VehicleSpec

from . import kernels
from .frames import quat_to_dcm
from .kernels import G

F64 = NDArray[np.float64]
_GRAVITY_ENU = np.array([0.0, 0.0, G])


@dataclass(frozen=True)
class Airframe:
    mass_kg: float
    inertia_kg_m2: F64
    rotor_pos_flu_m: F64      # (4, 2) x, y of each rotor
    rotor_yaw_sign: F64       # (4,) reaction-moment sign about +z (FLU)
    yaw_moment_coefficient_m: float
    rotor_max_thrust_n: float
    rotor_min_thrust_n: float
    motor_time_constant_s: float
    drag_coefficient: float
    thrust_model_factor: float
    layout: str

    @staticmethod
    def from_spec(v: VehicleSpec) -> Airframe:
        L = v.arm_length_m
        if v.rotor_layout == "plus":
            # The paper's numbering: u2 = L(F2 - F4) roll, u3 = L(F3 - F1) pitch,
            # u4 = M1 - M2 + M3 - M4: rotors 1 front, 2 left, 3 back, 4 right.
            pos = np.array([[L, 0.0], [0.0, L], [-L, 0.0], [0.0, -L]])
            sign = np.array([1.0, -1.0, 1.0, -1.0])
        else:
            # PX4 quad x: 1 front-right (CCW), 2 back-left (CCW), 3 front-left (CW),
            # 4 back-right (CW); a CCW rotor's reaction moment is clockwise (-z, FLU).
            a = L / np.sqrt(2.0)
            pos = np.array([[a, -a], [-a, a], [a, a], [-a, -a]])
            sign = np.array([-1.0, -1.0, 1.0, 1.0])
        return Airframe(v.mass_kg, np.asarray(v.inertia_kg_m2, float), pos, sign,
                        v.yaw_moment_coefficient_m, v.rotor_max_thrust_n, v.rotor_min_thrust_n,
                        v.motor_time_constant_s, v.drag_coefficient, v.thrust_model_factor,
                        v.rotor_layout)

    def effectiveness(self) -> F64:
        """[total thrust; Mx; My; Mz] = E @ F (FLU)."""
        x, y = self.rotor_pos_flu_m[:, 0], self.rotor_pos_flu_m[:, 1]
        return np.vstack([np.ones(4), y, -x, self.rotor_yaw_sign * self.yaw_moment_coefficient_m])

    def hover_command(self) -> float:
        """The normalized command at which four rotors carry the weight."""
        return float(kernels.thrust_curve_inverse(self.mass_kg * G / (4 * self.rotor_max_thrust_n),
                                                  float(self.thrust_model_factor)))


@dataclass
class PlantState:
    pos_enu_m: F64 = field(default_factory=lambda: np.zeros(3))
    vel_enu_m_s: F64 = field(default_factory=lambda: np.zeros(3))
    q_enu_flu: F64 = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    rates_flu_rad_s: F64 = field(default_factory=lambda: np.zeros(3))
    rotor_thrust_n: F64 = field(default_factory=lambda: np.zeros(4))

    def vector(self) -> F64:
        return np.concatenate([self.pos_enu_m, self.vel_enu_m_s, self.q_enu_flu,
                               self.rates_flu_rad_s, self.rotor_thrust_n])

    @staticmethod
    def from_vector(x: F64) -> PlantState:
        q = x[6:10] / np.linalg.norm(x[6:10])
        return PlantState(x[0:3].copy(), x[3:6].copy(), q, x[10:13].copy(), x[13:17].copy())


class Plant:
    """Rigid body + rotors. `step(dt, rotor_cmd)` advances by RK4; rotor_cmd normalized 0..1."""

    def __init__(self, airframe: Airframe, state: PlantState | None = None) -> None:
        self.af = airframe
        self.state = state or PlantState()
        self.wind_enu_m_s = np.zeros(3)
        self.on_ground = bool(self.state.pos_enu_m[2] <= 0.0)
        self._E = airframe.effectiveness()
        # the constants of the kernels (mock_vehicle.kernels), as one float vector
        self._body = np.array([airframe.mass_kg, *np.asarray(airframe.inertia_kg_m2, float),
                               airframe.drag_coefficient / airframe.mass_kg, airframe.motor_time_constant_s,
                               *self._E[1:].ravel()], dtype=np.float64)
        self._thrust_args = (float(airframe.thrust_model_factor), float(airframe.rotor_max_thrust_n))

    def derivatives(self, x: F64, f_cmd: F64) -> F64:
        """dx/dt of the 17-state vector [p, v, q, w, F] (the rigid body and the motors)."""
        out = np.empty(17)
        kernels.rigid_body_rhs(np.asarray(x, float), np.asarray(f_cmd, float), self._body,
                               np.asarray(self.wind_enu_m_s, float), out)
        return out

    def step(self, dt: float, rotor_cmd: F64) -> None:
        fc = kernels.thrust_curve(np.asarray(rotor_cmd, float), *self._thrust_args)
        x = kernels.rk4_step(self.state.vector(), fc, self._body, np.asarray(self.wind_enu_m_s, float), float(dt))
        st = PlantState(x[0:3], x[3:6], x[6:10], x[10:13], x[13:17])
        # Ground contact: the vehicle rests on z = 0 and never sinks; on contact it is
        # levelled (keeping its heading) unless the rotors lift it.
        weight = self.af.mass_kg * G
        if st.pos_enu_m[2] <= 0.0:
            st.pos_enu_m[2] = 0.0
            lifting = np.sum(st.rotor_thrust_n) * quat_to_dcm(st.q_enu_flu)[2, 2] > weight
            if not lifting or st.vel_enu_m_s[2] < 0:
                st.vel_enu_m_s[:] = 0.0
                yaw = np.arctan2(quat_to_dcm(st.q_enu_flu)[1, 0], quat_to_dcm(st.q_enu_flu)[0, 0])
                st.q_enu_flu = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
                st.rates_flu_rad_s[:] = 0.0
            self.on_ground = True
        else:
            self.on_ground = False
        self.state = st

    def specific_force_flu(self) -> F64:
        """What an accelerometer measures (body FLU), for HIGHRES_IMU-like telemetry."""
        r = quat_to_dcm(self.state.q_enu_flu)
        thrust = np.sum(self.state.rotor_thrust_n)
        drag = -(self.af.drag_coefficient / self.af.mass_kg) * (self.state.vel_enu_m_s - self.wind_enu_m_s)
        return np.array([0.0, 0.0, thrust / self.af.mass_kg]) + r.T @ drag


def eq3_euler_rhs(x: F64, u: F64, mass_kg: float, inertia: F64, drag: float = 0.0) -> F64:
    """The paper's eq. (3), Z-X-Y Euler form: x = [r, v, phi, theta, psi, p, q, r], u = [u1..u4].
    Kept beside the quaternion form so a test can compare the two for small motions."""
    _, _, _, vx, vy, vz, phi, th, psi, p, q, r = x
    u1, u2, u3, u4 = u
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
    ixx, iyy, izz = inertia
    return np.array([
        vx, vy, vz,
        (cp * st + ct * sf * sp) * u1 / mass_kg - drag / mass_kg * vx,
        (sp * st - ct * sf * cp) * u1 / mass_kg - drag / mass_kg * vy,
        cf * ct * u1 / mass_kg - G - drag / mass_kg * vz,
        p * ct + r * st,
        p * st * sf / cf + q - r * ct * sf / cf,
        -p * st / cf + r * ct / cf,
        (u2 - (izz - iyy) * q * r) / ixx,
        (u3 - (ixx - izz) * p * r) / iyy,
        (u4 - (iyy - ixx) * p * q) / izz,
    ])
