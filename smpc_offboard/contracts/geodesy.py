"""The world frame on the Earth: a geodetic anchor (lat, lon, alt) at the world origin, ENU
axes there. Pure (pymap3d on the WGS-84 ellipsoid); altitudes are whatever the vehicle
reports (PX4: AMSL), used only as differences.

A real vehicle's LOCAL_POSITION_NED origin is its EKF origin (GPS_GLOBAL_ORIGIN), wherever
it booted: with an anchor, the daemon places that origin in the world from the vehicle's own
report instead of a typed --local-origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pymap3d
from numpy.typing import NDArray

F64 = NDArray[np.float64]
LLA = tuple[float, float, float]

PX4_SIH_DEFAULT_HOME: LLA = (47.397742, 8.545594, 488.0)  # PX4 SITL (SIH) boots here


def check_lla(lla: Sequence[float], what: str = "position") -> LLA:
    lat, lon, alt = (float(v) for v in lla)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1e3 <= alt <= 1e5):
        raise ValueError(f"{what} ({lat}, {lon}, {alt}) is not a latitude, longitude and altitude")
    return lat, lon, alt


def lla_to_world_enu(lla: Sequence[float], anchor: Sequence[float]) -> F64:
    """A geodetic point in the world frame (ENU at the anchor), m."""
    e, n, u = pymap3d.geodetic2enu(*lla, *anchor)
    return np.array([float(e), float(n), float(u)])


def world_enu_to_lla(pos_enu_m: Sequence[float], anchor: Sequence[float]) -> LLA:
    lat, lon, alt = pymap3d.enu2geodetic(*pos_enu_m, *anchor)
    return float(lat), float(lon), float(alt)


def local_origin_from_gps_origin(origin_lla: Sequence[float], anchor: Sequence[float]) -> F64:
    """The vehicle's local-frame origin in the world, from GPS_GLOBAL_ORIGIN."""
    return lla_to_world_enu(origin_lla, anchor)


def local_origin_from_home(home_lla: Sequence[float], home_local_enu_m: Sequence[float] | F64,
                           anchor: Sequence[float]) -> F64:
    """The same from HOME_POSITION: home's geodetic position less home's local position (ENU:
    the caller converts HOME_POSITION's NED at the MAVLink boundary)."""
    return lla_to_world_enu(home_lla, anchor) - np.asarray(home_local_enu_m, dtype=float)
