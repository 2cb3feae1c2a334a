"""The quadrotor model the controller believes: the paper's eq. (1)-(3) and its linearizations.

World ENU, body FLU, Z-X-Y Euler angles (R = Rz(psi) Rx(phi) Ry(theta)), as the paper.
Two prediction models, both linearized about hover at a held yaw and discretized by
zero-order hold at the MPC step:

- `attitude` (default): translation of eq. (3) with roll, pitch and collective thrust as
  inputs, the autopilot's attitude loop as a first-order lag. State [p(3), v(3), phi, theta],
  input [phi_cmd, theta_cmd, a_z] (a_z: vertical acceleration from thrust above hover).
- `full`: the paper's 12 states [p, v, phi, theta, psi, p, q, r] with inputs
  [u1 - m g, u2, u3, u4] (thrust deviation and body moments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.signal import cont2discrete

from smpc_offboard.contracts.tomlconf import spec

GRAVITY_M_S2 = 9.80665
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters the controller believes (the daemon's model config)."""

    mass_kg: float = spec(1.5, gt=0.0)
    inertia_kg_m2: tuple[float, float, float] = spec((0.029, 0.029, 0.055), gt=0.0)
    arm_length_m: float = spec(0.23, gt=0.0)
    rotor_max_thrust_n: float = spec(7.0, gt=0.0, doc="per rotor")
    drag_coefficient: float = spec(0.1, ge=0.0, doc="linear drag, N per m/s")
    yaw_moment_coefficient_m: float = spec(0.016, gt=0.0)

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * self.rotor_max_thrust_n

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY_M_S2


def dynamics_eq3(x: F64, u: F64, p: QuadParams) -> F64:
    """The paper's eq. (3), plus linear drag: x = [r, v, phi, theta, psi, p, q, r_rate]."""
    m = p.mass_kg
    ixx, iyy, izz = p.inertia_kg_m2
    _, _, _, vx, vy, vz, phi, th, psi, wp, wq, wr = x
    u1, u2, u3, u4 = u
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
    cp, sp = np.cos(psi), np.sin(psi)
    drag = p.drag_coefficient / m
    ax = (cp * st + ct * sf * sp) * u1 / m - drag * vx
    ay = (sp * st - ct * sf * cp) * u1 / m - drag * vy
    az = (cf * ct) * u1 / m - GRAVITY_M_S2 - drag * vz
    dphi = wp * ct + wr * st
    dth = wp * (st * sf / cf) + wq - wr * (ct * sf / cf)
    dpsi = -wp * (st / cf) + wr * (ct / cf)
    dwp = (u2 - (izz - iyy) * wq * wr) / ixx
    dwq = (u3 - (ixx - izz) * wp * wr) / iyy
    dwr = (u4 - (iyy - ixx) * wp * wq) / izz
    return np.array([vx, vy, vz, ax, ay, az, dphi, dth, dpsi, dwp, dwq, dwr])


def linearize_eq3(p: QuadParams, psi: float = 0.0) -> tuple[F64, F64]:
    """Analytic Jacobians of eq. (3) at hover with yaw psi: (A 12x12, B 12x4)."""
    g = GRAVITY_M_S2
    ixx, iyy, izz = p.inertia_kg_m2
    c, s = np.cos(psi), np.sin(psi)
    drag = p.drag_coefficient / p.mass_kg
    a = np.zeros((12, 12))
    a[0:3, 3:6] = np.eye(3)
    a[3:6, 3:6] = -drag * np.eye(3)
    a[3, 6], a[3, 7] = g * s, g * c   # d ax / d phi, d theta
    a[4, 6], a[4, 7] = -g * c, g * s
    a[6:9, 9:12] = np.eye(3)
    b = np.zeros((12, 4))
    b[5, 0] = 1.0 / p.mass_kg
    b[9, 1], b[10, 2], b[11, 3] = 1.0 / ixx, 1.0 / iyy, 1.0 / izz
    return a, b


def zoh(a: F64, b: F64, dt: float) -> tuple[F64, F64]:
    """Zero-order-hold discretization (scipy)."""
    n = a.shape[0]
    ad, bd, *_ = cont2discrete((a, b, np.eye(n), np.zeros((n, b.shape[1]))), dt, method="zoh")
    return np.asarray(ad), np.asarray(bd)


ModelKind = Literal["attitude", "full"]


@dataclass(frozen=True)
class StateLayout:
    """The prediction model's state vector by name (world ENU, yaw frame for the tilt):
    [p(3), v(3), phi, theta] for the attitude model, then [psi, p, q, r] for the full one."""

    nx: int
    pos: slice = field(default_factory=lambda: slice(0, 3))
    vel: slice = field(default_factory=lambda: slice(3, 6))
    tilt: slice = field(default_factory=lambda: slice(6, 8))   # phi, theta
    yaw: int | None = None                                     # psi off the linearization yaw (full model)
    rates: slice | None = None                                 # body rates (full model)

    @property
    def attitude(self) -> slice:
        """phi, theta and (full model) psi."""
        return slice(self.tilt.start, self.tilt.stop + (self.yaw is not None))


ATTITUDE_STATES = StateLayout(nx=8)
FULL_STATES = StateLayout(nx=12, yaw=8, rates=slice(9, 12))


@dataclass(frozen=True)
class PredictionModel:
    """A linear prediction model about hover at yaw psi, in world ENU."""

    kind: ModelKind
    params: QuadParams
    roll_time_constant_s: float = 0.15
    pitch_time_constant_s: float = 0.15

    @property
    def states(self) -> StateLayout:
        return ATTITUDE_STATES if self.kind == "attitude" else FULL_STATES

    @property
    def nx(self) -> int:
        return self.states.nx

    @property
    def nu(self) -> int:
        return 3 if self.kind == "attitude" else 4

    def continuous(self, psi: float) -> tuple[F64, F64]:
        if self.kind == "full":
            return linearize_eq3(self.params, psi)
        a12, _ = linearize_eq3(self.params, psi)
        a = np.zeros((8, 8))
        a[0:6, 0:8] = a12[0:6, 0:8]
        a[6, 6] = -1.0 / self.roll_time_constant_s
        a[7, 7] = -1.0 / self.pitch_time_constant_s
        b = np.zeros((8, 3))
        b[6, 0] = 1.0 / self.roll_time_constant_s
        b[7, 1] = 1.0 / self.pitch_time_constant_s
        b[5, 2] = 1.0
        return a, b

    def discrete(self, psi: float, dt: float) -> tuple[F64, F64]:
        return zoh(*self.continuous(psi), dt)

    def reference(self, acc_enu: F64, vel_enu: F64, psi: float) -> tuple[F64, F64]:
        """Steady attitude and input that produce a reference acceleration (drag included).

        acc_enu, vel_enu: (K, 3). Returns (attitude (K, 2) [phi, theta], input (K, nu)).
        """
        g = GRAVITY_M_S2
        need = acc_enu + (self.params.drag_coefficient / self.params.mass_kg) * vel_enu
        c, s = math.cos(psi) / g, math.sin(psi) / g
        att = np.empty((len(need), 2))
        att[:, 1] = c * need[:, 0] + s * need[:, 1]   # theta
        att[:, 0] = s * need[:, 0] - c * need[:, 1]   # phi
        if self.kind == "attitude":
            u = np.empty((len(need), 3))
            u[:, 0:2] = att
            u[:, 2] = need[:, 2]
        else:
            u = np.zeros((len(need), 4))
            u[:, 0] = self.params.mass_kg * need[:, 2]
        return att, u

    def state_from(self, pos_rel: F64, vel: F64, phi: float, theta: float, psi_dev: float,
                   rates_flu: F64) -> F64:
        s = self.states
        x = np.zeros(s.nx)
        x[s.pos], x[s.vel], x[s.tilt] = pos_rel, vel, (phi, theta)
        if s.yaw is not None and s.rates is not None:
            x[s.yaw] = psi_dev
            x[s.rates] = rates_flu  # Euler rates equal body rates at hover; rates_flu are p, q, r
        return x
