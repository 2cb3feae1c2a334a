"""A small pymavlink client for the loopback tests: listens where an offboard client would."""

from __future__ import annotations

import os
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("common")
# periodic telemetry: dropped when skipped; everything else is kept for a later recv
STREAMS = {"HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY", "HIGHRES_IMU",
           "ATTITUDE_TARGET", "EXTENDED_SYS_STATE", "SYS_STATUS", "ESTIMATOR_STATUS", "HOME_POSITION",
           "BATTERY_STATUS", "BAD_DATA"}


class Client:
    def __init__(self, port: int, sysid: int = 255, compid: int = 190) -> None:
        self.backlog: list[Any] = []
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid, dialect="common")

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def recv(self, types: str | list[str], timeout: float = 5.0, cond: Any = None) -> Any:
        deadline = time.monotonic() + timeout
        wanted = [types] if isinstance(types, str) else types
        for i, m in enumerate(self.backlog):
            if m.get_type() in wanted and (cond is None or cond(m)):
                return self.backlog.pop(i)
        while time.monotonic() < deadline:
            m = self.conn.recv_match(blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if m is None:
                continue
            if m.get_type() in wanted and (cond is None or cond(m)):
                return m
            if m.get_type() not in STREAMS:
                self.backlog.append(m)  # kept for a later recv
        raise TimeoutError(f"no {types} within {timeout} s")

    def heartbeat(self) -> None:
        if getattr(self.conn, "last_address", None) is None:  # udpin learns its peer from a datagram
            self.recv("HEARTBEAT", 5.0)
        self.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, 0)

    def command(self, cmd: int, *params: float, timeout: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, cmd, 0, *p)
        ack = self.recv("COMMAND_ACK", timeout, cond=lambda m: m.command == cmd)
        return int(ack.result)

    def mode(self, timeout: float = 3.0) -> tuple[int, int, int]:
        hb = self.recv("HEARTBEAT", timeout, cond=lambda m: m.get_srcComponent() == 1)
        return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF, hb.base_mode

    def wait_mode(self, main: int, sub: int | None = None, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m, s, _ = self.mode(timeout=max(0.1, deadline - time.monotonic()))
            if m == main and (sub is None or s == sub):
                return True
        return False

    def drain(self) -> list[Any]:
        """Read what is waiting (the vehicle sends ~300 datagrams/s: a client that stops
        reading overflows its socket buffer and loses ACKs)."""
        out = []
        while (m := self.conn.recv_match(blocking=False)) is not None:
            out.append(m)
        self.backlog.extend(x for x in out if x.get_type() not in STREAMS)
        return out

    def setpoint(self, q: list[float], thrust: float, type_mask: int = 7) -> None:
        self.mav.set_attitude_target_send(0, 1, 1, type_mask, q, 0.0, 0.0, 0.0, thrust)

    def close(self) -> None:
        self.conn.close()
