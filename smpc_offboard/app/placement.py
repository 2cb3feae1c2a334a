"""Where the vehicle's local frame sits in the world, before anything is flown among obstacles."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from smpc_offboard.app import events as ev
from smpc_offboard.app.config import DaemonConfig, world_anchor
from smpc_offboard.app.loop import Clock
from smpc_offboard.app.setup import FlightAbort
from smpc_offboard.contracts import geodesy
from smpc_offboard.contracts.events import Event
from smpc_offboard.core import frames
from smpc_offboard.io.mavlink import px4
from smpc_offboard.io.mavlink.link import VehicleLink


def place_vehicle(link: VehicleLink, cfg: DaemonConfig, clock: Clock, *, shadow: bool,
                  stopped: Callable[[float], bool], emit: Callable[[Event], None]) -> np.ndarray:
    """The vehicle's local NED origin in the world (ENU), set on the link: from its
    GPS_GLOBAL_ORIGIN (or HOME_POSITION) when the world has a geodetic anchor, else the
    configured local origin (--local-origin), else refuse (exit 2): a controller that does not
    know where the vehicle is in the world must not fly it among obstacles. `stopped(s)` waits
    s seconds and says whether a stop was asked for."""
    fcfg, mono = cfg.flight, clock.monotonic
    anchor = world_anchor(cfg)
    origin: np.ndarray | None = None
    how, heights = "", "the anchor"
    if anchor is not None:
        if not shadow:  # shadow sends nothing: wait for what the vehicle streams (HOME_POSITION)
            for mid in (px4.MSG_GPS_GLOBAL_ORIGIN, px4.MSG_HOME_POSITION):
                link.request_message(mid)
        deadline = mono() + fcfg.placement_wait_s
        while origin is None:
            gps, home = link.geodetic_reports()
            if gps is not None:
                origin, how = geodesy.local_origin_from_gps_origin(gps, anchor), "GPS_GLOBAL_ORIGIN"
            elif home is not None and mono() > deadline - fcfg.placement_wait_s / 2:
                origin = geodesy.local_origin_from_home(home[0], frames.ned_to_enu(home[1]), anchor)
                how = "HOME_POSITION"
            elif mono() > deadline or stopped(0.05):
                break
    if origin is not None and fcfg.heights == "home" and anchor is not None:
        home = link.geodetic_reports()[1]
        while home is None and mono() < deadline and not stopped(0.05):   # it comes with the GPS origin
            home = link.geodetic_reports()[1]
        origin, heights = heights_from_home(origin, home)
    if origin is not None and fcfg.local_origin_enu_m is not None:
        off = float(np.linalg.norm(origin - np.asarray(fcfg.local_origin_enu_m)))
        if off > 1.0:
            emit(ev.PLACEMENT_DISAGREES(clock.wall(), source=how, offset_m=off,
                                        configured=list(fcfg.local_origin_enu_m)))
    if origin is None and fcfg.local_origin_enu_m is not None:
        origin, how, heights = np.asarray(fcfg.local_origin_enu_m, float), "local_origin_enu_m", "local_origin_enu_m"
    if origin is None:
        why = ("the world has no geodetic anchor (scenario.world_origin_lla / flight.world_origin_lla)"
               if anchor is None else f"no GPS_GLOBAL_ORIGIN or HOME_POSITION within {fcfg.placement_wait_s:g} s")
        raise FlightAbort(2, f"pre-arm: REFUSED: cannot place the vehicle in the world: {why}, "
                             "and no --local-origin given")
    link.set_local_origin(origin)
    emit(ev.PLACED(clock.wall(), x=origin[0], y=origin[1], z=origin[2], source=how, heights=heights))
    return origin


def heights_from_home(origin_enu_m: np.ndarray, home: tuple[tuple[float, float, float], tuple[float, float, float]]
                      | None) -> tuple[np.ndarray, str]:
    """The origin with its height set so that the vehicle's home is at world height 0 (without
    HOME_POSITION, the EKF origin: PX4 sets it where the vehicle started). Why: the scenario's
    anchor altitude and the vehicle's own (PX4 SIH's SIH_LOC_H0 489.4 m against the shipped
    anchors' 488.0 m; a real GPS's 2-5 m vertical error) put the ground 1-5 m off, and a mission
    at 10 m at 8.6 m above the take-off point; obstacles are cylinders, so only heights move."""
    out = np.array(origin_enu_m, dtype=float)
    if home is None:
        out[2] = 0.0
        return out, "the EKF origin"
    out[2] = -float(frames.ned_to_enu(home[1])[2])   # home's local height up, taken off: home at 0
    return out, "HOME_POSITION"
