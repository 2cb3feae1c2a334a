"""Every ENU/NED, FLU/FRD and quaternion-order conversion of smpc_offboard, in one place.

World ENU (x east, y north, z up) vs PX4's local NED; body FLU vs PX4's FRD. MAVLink
quaternions are (w, x, y, z) and give the FRD body's attitude in NED (they rotate FRD
vectors into NED); scipy's Rotation uses (x, y, z, w). Nothing else in the package flips
an axis or reorders a quaternion.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

F64 = NDArray[np.float64]

# ENU <-> NED is a proper rotation (swap x/y, negate z); it is its own inverse.
_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD: a rotation of pi about x; also its own inverse.
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
_ROT_NED_ENU = Rotation.from_matrix(_R_NED_ENU)
_ROT_FLU_FRD = Rotation.from_matrix(_R_FLU_FRD)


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


def q_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> F64:
    """Attitude of the FLU body in ENU -> attitude of the FRD body in NED (MAVLink's q)."""
    rot = _ROT_NED_ENU * rotation_from_wxyz(q_enu_flu) * _ROT_FLU_FRD
    return wxyz_from_rotation(rot)


def q_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> F64:
    """MAVLink's attitude quaternion (FRD in NED) -> attitude of the FLU body in ENU."""
    rot = _ROT_NED_ENU * rotation_from_wxyz(q_ned_frd) * _ROT_FLU_FRD
    return wxyz_from_rotation(rot)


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


def world_enu_to_local_ned(pos_enu_m: ArrayLike, local_origin_enu_m: Sequence[float]) -> F64:
    return enu_to_ned(np.asarray(pos_enu_m, dtype=float) - np.asarray(local_origin_enu_m))


def body_z_enu(q_enu_flu: ArrayLike) -> F64:
    """The thrust direction (body +z, FLU) expressed in ENU."""
    return np.asarray(rotation_from_wxyz(q_enu_flu).apply([0.0, 0.0, 1.0]))
