"""The mock's own NED/ENU and FRD/FLU conversions (kept apart from smpc_offboard.core.frames on
purpose: a shared mistake could not hide). The plant is world ENU / body FLU; MAVLink is
local NED / body FRD with (w, x, y, z) quaternions."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import kernels

F64 = NDArray[np.float64]
Rows = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def enu_ned(v: F64) -> F64:
    """ENU -> NED, and NED -> ENU (an involution)."""
    return np.array([v[1], v[0], -v[2]])


def flu_frd(v: F64) -> F64:
    """FLU -> FRD, and back."""
    return np.array([v[0], -v[1], -v[2]])


def quat_to_dcm(q: F64) -> F64:
    """The rotation matrix of a unit quaternion (w, x, y, z) (kernels.dcm_rows)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(kernels.dcm_rows(w, x, y, z))


def dcm_to_quat(r: F64 | Rows) -> F64:
    """The unit quaternion (w >= 0) of a rotation matrix (kernels.dcm_to_quat)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = r.tolist() if isinstance(r, np.ndarray) else r
    return np.array(kernels.dcm_to_quat(float(a00), float(a01), float(a02), float(a10), float(a11), float(a12),
                                        float(a20), float(a21), float(a22)))


def _flip_frames(q: F64) -> F64:
    """An attitude from ENU/FLU to NED/FRD, or back: the quaternion of T R(q) B, with T the
    ENU <-> NED swap (x and y exchanged, z negated) and B the FLU <-> FRD one (y and z
    negated) (kernels.flip_frames)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(kernels.flip_frames(w, x, y, z))


def q_enu_flu_to_ned_frd(q: F64) -> F64:
    return _flip_frames(q)


def q_ned_frd_to_enu_flu(q: F64) -> F64:
    return _flip_frames(q)


def euler_ned_frd(q_ned_frd: F64) -> tuple[float, float, float]:
    """PX4's roll, pitch, yaw (Z-Y-X Tait-Bryan) of an FRD-in-NED quaternion."""
    r = quat_to_dcm(q_ned_frd)
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def quat_mul(a: F64, b: F64) -> F64:
    """Hamilton product a * b (w first): b's rotation, then a's (kernels.quat_mul)."""
    return np.array(kernels.quat_mul(*(float(v) for v in a), *(float(v) for v in b)))


def quat_conj(q: F64) -> F64:
    """The inverse of a unit quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def cross3(a: F64, b: F64) -> F64:
    """a x b for 3-vectors, written out: np.cross costs ten times more on one pair, and the
    plant calls it four times a step."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


PX4_SIH_DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # where PX4 SITL (SIH) boots


def enu_to_lla(pos_enu_m: F64, anchor_lla: tuple[float, float, float]) -> tuple[float, float, float]:
    """World ENU (m) to latitude, longitude (deg), altitude (m) with the world anchored at anchor_lla."""
    import pymap3d

    lat, lon, alt = pymap3d.enu2geodetic(float(pos_enu_m[0]), float(pos_enu_m[1]), float(pos_enu_m[2]), *anchor_lla)
    return float(lat), float(lon), float(alt)
