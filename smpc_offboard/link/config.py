"""The vehicle link's configuration (the [link] table of the daemon's TOML)."""

from __future__ import annotations

from dataclasses import dataclass

from ..tomlconf import spec


@dataclass(frozen=True)
class LinkConfig:
    connection: str = spec("udpin:127.0.0.1:14540", doc="pymavlink connection string (udpin:, udpout:, tcp:, serial)")
    baud: int = spec(921600, gt=0, doc="serial links")
    source_system: int = spec(1, ge=1, le=255, doc="our MAVLink system id (PX4: same as the vehicle)")
    source_component: int = spec(191, ge=1, le=255, doc="MAV_COMP_ID_ONBOARD_COMPUTER")
    target_system: int = spec(0, ge=0, le=255, doc="vehicle system id; 0: the first autopilot heard")
    heartbeat_timeout_s: float = spec(10.0, gt=0.0, doc="wait this long for the vehicle at start")
    telemetry_rate_hz: float = spec(50.0, ge=1.0, le=500.0, doc="requested LOCAL_POSITION_NED / ATTITUDE_QUATERNION")
    command_timeout_s: float = spec(1.0, gt=0.0)
    command_retries: int = spec(3, ge=0, le=10)
