"""The mock's own NED/ENU and FRD/FLU conversions (kept apart from smpc_offboard.frames on
purpose: a shared mistake could not hide). The plant is world ENU / body FLU; MAVLink is
local NED / body FRD with (w, x, y, z) quaternions."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
_T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED
_B = np.diag([1.0, -1.0, -1.0])                                     # FLU <-> FRD


def enu_ned(v: F64) -> F64:
    """ENU -> NED, and NED -> ENU (an involution)."""
    return np.array([v[1], v[0], -v[2]])


def flu_frd(v: F64) -> F64:
    """FLU -> FRD, and back."""
    return np.array([v[0], -v[1], -v[2]])


def quat_to_dcm(q: F64) -> F64:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def dcm_to_quat(r: F64) -> F64:
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def q_enu_flu_to_ned_frd(q: F64) -> F64:
    return dcm_to_quat(_T @ quat_to_dcm(q) @ _B)


def q_ned_frd_to_enu_flu(q: F64) -> F64:
    return dcm_to_quat(_T @ quat_to_dcm(q) @ _B)


def euler_ned_frd(q_ned_frd: F64) -> tuple[float, float, float]:
    """PX4's roll, pitch, yaw (Z-Y-X Tait-Bryan) of an FRD-in-NED quaternion."""
    r = quat_to_dcm(q_ned_frd)
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def quat_mul(a: F64, b: F64) -> F64:
    """Hamilton product a * b (w first): b's rotation, then a's."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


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
