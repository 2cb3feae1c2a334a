"""Every ENU/NED, FLU/FRD, quaternion-order and Euler-angle conversion of smpc_offboard, in one place.

World ENU (x east, y north, z up) vs PX4's local NED; body FLU vs PX4's FRD. MAVLink
quaternions are (w, x, y, z) and give the FRD body's attitude in NED (they rotate FRD
vectors into NED); scipy's Rotation uses (x, y, z, w). Nothing else in the package flips
an axis or reorders a quaternion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]

# ENU <-> NED is a proper rotation (swap x/y, negate z: pi about (1, 1, 0)/sqrt(2)); FLU <->
# FRD is pi about x. Each is its own inverse (tests compare the closed forms with scipy).


def enu_to_ned(v_enu: ArrayLike) -> F64:
    """A vector (or N x 3 vectors) from ENU to NED."""
    v = np.asarray(v_enu, dtype=float)
    return v[..., [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


def ned_to_enu(v_ned: ArrayLike) -> F64:
    """A vector (or N x 3 vectors) from NED to ENU."""
    return enu_to_ned(v_ned)  # the map is an involution


def flu_to_frd(v_flu: ArrayLike) -> F64:
    v = np.asarray(v_flu, dtype=float)
    return v * np.array([1.0, -1.0, -1.0])


def frd_to_flu(v_frd: ArrayLike) -> F64:
    return flu_to_frd(v_frd)


def wxyz_to_xyzw(q_wxyz: ArrayLike) -> F64:
    q = np.asarray(q_wxyz, dtype=float)
    return q[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q_xyzw: ArrayLike) -> F64:
    q = np.asarray(q_xyzw, dtype=float)
    return q[..., [3, 0, 1, 2]]


def rotation_from_wxyz(q_wxyz: ArrayLike) -> Rotation:
    return Rotation.from_quat(wxyz_to_xyzw(q_wxyz))


def wxyz_from_rotation(rot: Rotation) -> F64:
    q = xyzw_to_wxyz(rot.as_quat())
    # One hemisphere (w >= 0) so round trips compare equal and the wire is deterministic.
    return q if q[..., 0] >= 0 else -q


def _flip_attitude(q: ArrayLike) -> F64:
    """a * q * b with a = R(NED<-ENU) = (0, 1, 1, 0)/sqrt(2) and b = R(FLU<-FRD) = (0, 1, 0, 0):
    both maps are their own inverses, so the same product turns ENU/FLU into NED/FRD and back.
    Closed form: a * q = (-(x + y), w + z, w - z, y - x) / sqrt(2), then (.) * b = (-m_x, m_w,
    m_z, -m_y). Normalized, w >= 0."""
    v = np.asarray(q, dtype=float).ravel()
    if v.shape != (4,):
        raise ValueError(f"not a quaternion: {q!r}")
    w, x, y, z = v
    r = np.array([-w - z, -x - y, y - x, z - w])
    n = math.sqrt(float(r @ r))
    if not (n > 0.0 and math.isfinite(n)):  # a zero or non-finite quaternion
        raise ValueError(f"not a quaternion: {q!r}")
    r /= n
    return r if r[0] >= 0 else -r


def q_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> F64:
    """Attitude of the FLU body in ENU -> attitude of the FRD body in NED (MAVLink's q)."""
    return _flip_attitude(q_enu_flu)


def q_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> F64:
    """MAVLink's attitude quaternion (FRD in NED) -> attitude of the FLU body in ENU."""
    return _flip_attitude(q_ned_frd)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (0 east, counter-clockwise) -> NED yaw (0 north, clockwise), wrapped."""
    return wrap_pi(np.pi / 2 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    return wrap_pi(np.pi / 2 - yaw_ned_rad)


def wrap_pi(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def local_ned_to_world_enu(pos_ned_m: ArrayLike, local_origin_enu_m: Sequence[float]) -> F64:
    """A position in the vehicle's local NED frame -> world ENU, given where the local origin is."""
    return ned_to_enu(pos_ned_m) + np.asarray(local_origin_enu_m, dtype=float)


def body_z_enu(q_enu_flu: ArrayLike) -> F64:
    """The thrust direction (body +z, FLU) expressed in ENU."""
    return np.asarray(rotation_from_wxyz(q_enu_flu).apply([0.0, 0.0, 1.0]))


# --- Z-X-Y Euler angles (the paper's eq. 3): R = Rz(psi) Rx(phi) Ry(theta), FLU body in ENU ---
# phi and theta are roll and pitch in the yaw frame; psi is the yaw every part of the
# package uses (the controller's reference, the daemon's level setpoints, the logs).

def rotation_zxy(phi: float, theta: float, psi: float) -> F64:
    """R from body to world for Z-X-Y Euler angles: Rz(psi) Rx(phi) Ry(theta)."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cf, -sf], [0.0, sf, cf]])
    ry = np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    return rz @ rx @ ry


def quat_zxy(phi: float, theta: float, psi: float) -> F64:
    """(w, x, y, z) of Rz(psi) Rx(phi) Ry(theta), w >= 0 (the product of the three halves).

    Scalar math on purpose: this runs every control tick, where numpy's per-call overhead
    on scalars costs more than the arithmetic."""
    cz, sz = math.cos(psi / 2), math.sin(psi / 2)
    cx, sx = math.cos(phi / 2), math.sin(phi / 2)
    cy, sy = math.cos(theta / 2), math.sin(theta / 2)
    q = np.array([cz * cx * cy - sz * sx * sy, cz * sx * cy - sz * cx * sy,
                  cz * cx * sy + sz * sx * cy, sz * cx * cy + cz * sx * sy])
    return q if q[0] >= 0 else -q


def euler_zxy_from_quat(q: F64) -> tuple[float, float, float]:
    """(phi, theta, psi) of the unit quaternion (w, x, y, z): euler_zxy_from_matrix of its
    rotation matrix, element by element."""
    w, x, y, z = (float(v) for v in q)
    phi = math.asin(min(max(2.0 * (y * z + w * x), -1.0), 1.0))
    theta = math.atan2(-2.0 * (x * z - w * y), 1.0 - 2.0 * (x * x + y * y))
    psi = math.atan2(-2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z))
    return phi, theta, psi


def euler_zxy_from_matrix(r: F64) -> tuple[float, float, float]:
    """(phi, theta, psi) of R = Rz(psi) Rx(phi) Ry(theta)."""
    phi = float(np.arcsin(np.clip(r[2, 1], -1.0, 1.0)))
    theta = float(np.arctan2(-r[2, 0], r[2, 2]))
    psi = float(np.arctan2(-r[0, 1], r[1, 1]))
    return phi, theta, psi


def yaw_enu_of(q_enu_flu: ArrayLike) -> float:
    """The Z-X-Y yaw psi of an attitude (0 east, counter-clockwise)."""
    return euler_zxy_from_quat(np.asarray(q_enu_flu, dtype=float))[2]


def level_q_enu_flu(yaw_enu_rad: float) -> F64:
    """A level attitude at this yaw."""
    return quat_zxy(0.0, 0.0, yaw_enu_rad)
