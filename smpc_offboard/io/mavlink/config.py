"""The vehicle link's configuration (the [link] table of the daemon's TOML)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from smpc_offboard.contracts.tomlconf import spec


class SigningKeyError(ValueError):
    pass


def load_signing_key(path: str | Path) -> bytes:
    """The MAVLink 2 signing secret: a file of one line, its 32 bytes as 64 hex characters."""
    p = Path(path)
    try:
        text = p.read_text().strip()
    except OSError as e:
        raise SigningKeyError(f"{p}: cannot read ({e.strerror})") from None
    if len(text) != 64 or any(c not in "0123456789abcdefABCDEF" for c in text):
        raise SigningKeyError(f"{p}: want the 32-byte secret as 64 hex characters on one line, "
                              f"got {len(text)} characters")
    return bytes.fromhex(text)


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
    signing_key_file: str = spec("", doc="MAVLink 2 signing: the secret's file (64 hex characters); empty: unsigned")

    def __post_init__(self) -> None:
        c = self.connection
        if c.startswith(("udpin:", "udp:", "udpout:", "tcp:", "tcpin:")):
            host, sep, port = c.split(":", 1)[1].rpartition(":")
            if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
                from smpc_offboard.contracts.tomlconf import ConfigError

                raise ConfigError([("connection", f"{c!r}: want KIND:HOST:PORT with a port 0-65535")])
