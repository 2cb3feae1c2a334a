"""The mock's MAVLink endpoint: pymavlink's encoder and parser over the mock's own sockets.

Each link binds its local port and sends to its default remote (PX4 SITL: the offboard link
from 14580 to 127.0.0.1:14540, the ground-station link from 18570 to 127.0.0.1:14550) until
a peer talks to it; it then answers that peer only (locked; with signing, the first correctly
signed one). Only the common dialect. Telemetry at PX4's onboard rates, changeable with
MAV_CMD_SET_MESSAGE_INTERVAL. Nothing received can crash it: bad datagrams are counted.
"""

from __future__ import annotations

import logging
import os
import socket
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from smpc_offboard.contracts.events import Event  # noqa: E402

from . import events as mev  # noqa: E402
from .autopilot import Autopilot  # noqa: E402
from .frames import euler_ned_frd, quat_to_dcm  # noqa: E402
from .mavlink_io import is_signed, new_mavlink, parse_datagram, setup_signing  # noqa: E402
from .px4_tables import Cmd, Mode, Result, param_from_wire, param_to_wire  # noqa: E402

log = logging.getLogger("mock_vehicle.endpoint")

class Msg(IntEnum):
    """The messages the mock sends, by MAVLink's ids."""

    HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
    ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
    ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
    LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    GPS_GLOBAL_ORIGIN = mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
    ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
    HIGHRES_IMU = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU
    BATTERY_STATUS = mavlink.MAVLINK_MSG_ID_BATTERY_STATUS
    AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    ESTIMATOR_STATUS = mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS
    HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION
    EXTENDED_SYS_STATE = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
    ODOMETRY = mavlink.MAVLINK_MSG_ID_ODOMETRY


ONBOARD_RATES_HZ: dict[int, float] = {  # PX4's onboard-mode defaults (px4-offboard-facts.md)
    Msg.HEARTBEAT: 1.0, Msg.ATTITUDE: 100.0, Msg.ATTITUDE_QUATERNION: 50.0, Msg.HIGHRES_IMU: 50.0,
    Msg.LOCAL_POSITION_NED: 30.0, Msg.ODOMETRY: 30.0, Msg.ATTITUDE_TARGET: 10.0, Msg.EXTENDED_SYS_STATE: 5.0,
    Msg.SYS_STATUS: 5.0, Msg.ESTIMATOR_STATUS: 1.0, Msg.HOME_POSITION: 0.5, Msg.BATTERY_STATUS: 0.5,
    Msg.GLOBAL_POSITION_INT: 5.0,
}
GCS_RATES_HZ: dict[int, float] = {
    Msg.HEARTBEAT: 1.0, Msg.ATTITUDE: 20.0, Msg.ATTITUDE_QUATERNION: 10.0, Msg.LOCAL_POSITION_NED: 10.0,
    Msg.EXTENDED_SYS_STATE: 2.0, Msg.SYS_STATUS: 2.0, Msg.HOME_POSITION: 0.5, Msg.BATTERY_STATUS: 0.5,
    Msg.GLOBAL_POSITION_INT: 5.0,
}
KNOWN_MSGS = frozenset(Msg)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
STATUSTEXT_SEVERITY = {"debug": mavlink.MAV_SEVERITY_DEBUG, "info": mavlink.MAV_SEVERITY_INFO,
                       "warning": mavlink.MAV_SEVERITY_WARNING, "error": mavlink.MAV_SEVERITY_ERROR,
                       "critical": mavlink.MAV_SEVERITY_CRITICAL}
PX4_VERSION = (1 << 24) | (16 << 16) | (0 << 8) | 255  # 1.16.0 release


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    other_peer: int = 0
    other_system: int = 0
    sent: int = 0
    send_errors: int = 0
    by_type: Counter[str] = field(default_factory=Counter)


class UdpLink:
    """One MAVLink link of the mock. Bind in open(), not in the constructor."""

    def __init__(self, name: str, local_port: int, remote: tuple[str, int], sysid: int, compid: int = 1,
                 bind_host: str = "127.0.0.1", signing_key: bytes | None = None) -> None:
        self.name = name
        self.local_port = local_port
        self.default_remote = remote
        self.peer: tuple[str, int] | None = None
        self.bind_host = bind_host
        self.sock: socket.socket | None = None
        self.mav = new_mavlink(self.send_bytes, sysid, compid)
        self.stats = LinkStats()
        self.rates_hz: dict[int, float] = {}
        self.next_send: dict[int, float] = {}
        if signing_key is not None:  # unsigned or wrongly signed frames then fail to decode: counted
            setup_signing(self.mav, signing_key)

    def open(self) -> None:
        # no SO_REUSEADDR: another process could bind the same port and take the datagrams
        # meant for the vehicle (and send as it); UDP needs no reuse to restart
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((self.bind_host, self.local_port))
        s.setblocking(False)
        self.local_port = s.getsockname()[1]
        self.sock = s

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def fileno(self) -> int:
        assert self.sock is not None
        return self.sock.fileno()

    @property
    def remote(self) -> tuple[str, int]:
        return self.peer or self.default_remote

    def send_bytes(self, buf: bytes) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto(buf, self.remote)
            self.stats.sent += 1
        except OSError:
            self.stats.send_errors += 1  # nobody listening yet (ICMP refused): keep going

    def receive(self) -> list[Any]:
        """Read every pending datagram; return valid messages from the (locked) peer."""
        out: list[Any] = []
        if self.sock is None:
            return out
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.stats.datagrams += 1
            if self.peer is not None and addr != self.peer:
                self.stats.other_peer += 1
                continue
            good, bad = parse_datagram(self.mav, data)
            self.stats.bad_data += bad
            if not good:
                continue
            if self.peer is None:
                if self.mav.signing.secret_key is not None and not any(is_signed(m) for m in good):
                    continue
                self.peer = addr
                log.info("%s link locked onto %s:%d", self.name, *addr)
            self.stats.messages += len(good)
            for m in good:
                self.stats.by_type[m.get_type()] += 1
            out.extend(good)
        return out


class Endpoint:
    """The mock's MAVLink side: decodes what arrives, drives the autopilot, sends telemetry."""

    def __init__(self, autopilot: Autopilot, links: list[UdpLink], statustext: bool = True) -> None:
        self.ap = autopilot
        self.links = links
        for ln in links:
            rates = ONBOARD_RATES_HZ if ln.name == "offboard" else GCS_RATES_HZ
            ln.rates_hz = dict(rates)
            ln.next_send = {mid: 0.0 for mid in rates}
        self.ignored: Counter[str] = Counter()
        self.setpoints_received = 0
        self.commands_received: list[int] = []
        self.statustext = statustext
        self._statustexts: deque[Event] = deque(maxlen=100)
        if statustext:
            autopilot.listeners.append(self._statustexts.append)
        self.on_command: Callable[[int, int], None] | None = None
        self.telemetry_gaps: list[tuple[float, float]] = []  # (start, seconds): fault injection

    def open(self) -> None:
        for ln in self.links:
            ln.open()

    def close(self) -> None:
        for ln in self.links:
            ln.close()

    # --- incoming -----------------------------------------------------------------------
    def poll(self) -> None:
        for ln in self.links:
            for m in ln.receive():
                try:
                    self._handle(ln, m)
                except Exception as e:  # never let one message stop the vehicle
                    self.ignored[f"error:{m.get_type()}"] += 1
                    log.warning("error handling %s: %s", m.get_type(), e)

    def _for_us(self, m: Any) -> bool:
        ts = getattr(m, "target_system", 0)
        if ts not in (0, self.ap.sysid):
            for ln in self.links:
                ln.stats.other_system += 1
            return False
        return True

    def _handle(self, ln: UdpLink, m: Any) -> None:
        t = m.get_type()
        if t == "HEARTBEAT":
            return
        if t == "SET_ATTITUDE_TARGET":
            if not self._for_us(m):
                return
            self.setpoints_received += 1
            rates = np.array([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate])
            if not self.ap.on_attitude_target(np.array(m.q, float), float(m.thrust), int(m.type_mask), rates):
                self.ignored["SET_ATTITUDE_TARGET:out_of_range"] += 1
            return
        if t in ("COMMAND_LONG", "COMMAND_INT"):
            if not self._for_us(m):
                return
            if t == "COMMAND_LONG":
                params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            else:
                params = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
            cmd = int(m.command)
            self.commands_received.append(cmd)
            try:
                result = self._command(ln, cmd, params)
            except Exception as e:  # PX4 answers every command: FAILED, never silence
                log.warning("command %d failed: %s", cmd, e)
                result = Result.FAILED
            ln.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
            if self.on_command:
                self.on_command(cmd, result)
            return
        if t == "PARAM_REQUEST_LIST":
            if self._for_us(m):
                names = sorted(self.ap.params)
                for i, n in enumerate(names):
                    self._param_value(ln, n, i, len(names))
            return
        if t == "PARAM_REQUEST_READ":
            if self._for_us(m):
                names = sorted(self.ap.params)
                name = m.param_id if m.param_index < 0 else (names[m.param_index] if m.param_index < len(names) else "")
                if name in self.ap.params:
                    self._param_value(ln, name, names.index(name), len(names))
            return
        if t == "PARAM_SET":
            if self._for_us(m):
                name = m.param_id
                names = sorted(self.ap.params)
                if name in self.ap.params:
                    v = param_from_wire(name, float(m.param_value), int(m.param_type))
                    if np.isfinite(v):
                        self.ap.params[name] = v
                        self.ap.emit(mev.PARAM_SET, name=name, value=v)
                    self._param_value(ln, name, names.index(name), len(names))
            return
        self.ignored[t] += 1

    def _param_value(self, ln: UdpLink, name: str, index: int, count: int) -> None:
        value, ptype = param_to_wire(name, self.ap.params[name])
        ln.mav.param_value_send(name.encode(), value, ptype, count, index)

    def _command(self, ln: UdpLink, cmd: int, p: tuple[float, ...]) -> Result:
        if cmd == Cmd.SET_MESSAGE_INTERVAL:
            mid, interval_us = int(p[0]), p[1]
            if interval_us < 0:
                ln.rates_hz.pop(mid, None)
            elif interval_us == 0:
                default = ONBOARD_RATES_HZ if ln.name == "offboard" else GCS_RATES_HZ
                if mid in default:
                    ln.rates_hz[mid] = default[mid]
                else:
                    ln.rates_hz.pop(mid, None)
            else:
                if mid not in KNOWN_MSGS or mid == Msg.AUTOPILOT_VERSION:
                    return Result.DENIED
                ln.rates_hz[mid] = min(1e6 / interval_us, 1000.0)
            ln.next_send[mid] = self.ap.t
            return Result.ACCEPTED
        if cmd == Cmd.REQUEST_MESSAGE:
            mid = int(p[0])
            if mid not in KNOWN_MSGS:
                return Result.DENIED
            self._send_message(ln, mid)
            return Result.ACCEPTED
        if cmd == Cmd.REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_message(ln, Msg.AUTOPILOT_VERSION)
            return Result.ACCEPTED
        return self.ap.command(cmd, p)

    # --- outgoing -----------------------------------------------------------------------
    def tick(self) -> None:
        """Send whatever telemetry is due at the autopilot's time."""
        t = self.ap.t
        if any(s <= t < s + d for s, d in self.telemetry_gaps):
            return  # silent (fault injection): the vehicle flies on, nothing is sent
        for ln in self.links:
            for mid, hz in list(ln.rates_hz.items()):
                if hz <= 0:
                    continue
                if t >= ln.next_send.get(mid, 0.0):
                    self._send_message(ln, mid)
                    ln.next_send[mid] = max(ln.next_send.get(mid, 0.0) + 1.0 / hz, t - 0.5 / hz)
        while self._statustexts:
            e = self._statustexts.popleft()
            sev = STATUSTEXT_SEVERITY[e.severity]
            for ln in self.links:
                ln.mav.statustext_send(sev, e.text[:50].encode())

    def _send_message(self, ln: UdpLink, mid: int) -> None:
        ap = self.ap
        tel = ap.telemetry()
        tb = int(tel.t * 1000) & 0xFFFFFFFF
        tu = int(tel.t * 1e6)
        mav = ln.mav
        if mid == Msg.HEARTBEAT:
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, self.base_mode(),
                               ap.mode.custom_mode, self.system_status())
        elif mid == Msg.ATTITUDE:
            roll, pitch, yaw = euler_ned_frd(tel.q_ned_frd)
            mav.attitude_send(tb, roll, pitch, yaw, *tel.rates_frd_rad_s)
        elif mid == Msg.ATTITUDE_QUATERNION:
            mav.attitude_quaternion_send(tb, *tel.q_ned_frd, *tel.rates_frd_rad_s)
        elif mid == Msg.LOCAL_POSITION_NED:
            mav.local_position_ned_send(tb, *tel.pos_ned_m, *tel.vel_ned_m_s)
        elif mid == Msg.ODOMETRY:
            # PX4 sends ODOMETRY velocity in the body (child) frame
            v_body = quat_to_dcm(tel.q_ned_frd).T @ tel.vel_ned_m_s
            nan21 = [float("nan")] * 21
            mav.odometry_send(tu, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, *tel.pos_ned_m,
                              list(tel.q_ned_frd), *v_body, *tel.rates_frd_rad_s, nan21, nan21, 0,
                              mavlink.MAV_ESTIMATOR_TYPE_VIO, 100)
        elif mid == Msg.ATTITUDE_TARGET:
            mav.attitude_target_send(tb, 0, list(tel.q_sp_ned_frd), 0.0, 0.0, 0.0, float(tel.thrust_sp))
        elif mid == Msg.EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, tel.landed_state)
        elif mid == Msg.SYS_STATUS:
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_AHRS
                       | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY)
            mav.sys_status_send(sensors, sensors, sensors, 200, 16200, 1000, 90, 0, 0, 0, 0, 0, 0)
        elif mid == Msg.ESTIMATOR_STATUS:
            flags = (mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ
                     | mavlink.ESTIMATOR_VELOCITY_VERT | mavlink.ESTIMATOR_POS_HORIZ_REL
                     | mavlink.ESTIMATOR_POS_HORIZ_ABS | mavlink.ESTIMATOR_POS_VERT_ABS)
            mav.estimator_status_send(tu, flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.8)
        elif mid == Msg.HOME_POSITION:
            home = ap.home_enu_m
            rel = home - ap.origin_enu_m
            h_ned = np.array([rel[1], rel[0], -rel[2]])
            lat, lon, alt = ap.lla_of(home)
            mav.home_position_send(_e7(lat), _e7(lon), int(round(alt * 1e3)), *h_ned, [1.0, 0.0, 0.0, 0.0],
                                   0.0, 0.0, 0.0, tu)
        elif mid == Msg.GPS_GLOBAL_ORIGIN:  # the EKF origin: the geodetic position of the local frame's origin
            lat, lon, alt = ap.lla_of(ap.origin_enu_m)
            mav.gps_global_origin_send(_e7(lat), _e7(lon), int(round(alt * 1e3)), tu)
        elif mid == Msg.GLOBAL_POSITION_INT:
            true = ap.true_state
            lat, lon, alt = ap.lla_of(true.pos_enu_m)
            _, _, home_alt = ap.lla_of(ap.home_enu_m)
            v = tel.vel_ned_m_s
            _, _, yaw = euler_ned_frd(tel.q_ned_frd)
            mav.global_position_int_send(tb, _e7(lat), _e7(lon), int(round(alt * 1e3)),
                                         int(round((alt - home_alt) * 1e3)), *(int(round(c * 100)) for c in v),
                                         int(round(np.degrees(yaw) % 360.0 * 100)) % 36000)
        elif mid == Msg.BATTERY_STATUS:
            mav.battery_status_send(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 2500,
                                    [4050, 4050, 4050, 4050] + [65535] * 6, 1000, -1, -1, 90)
        elif mid == Msg.HIGHRES_IMU:
            acc = ap.plant.specific_force_flu()
            acc_frd = np.array([acc[0], -acc[1], -acc[2]])
            mav.highres_imu_send(tu, *acc_frd, *tel.rates_frd_rad_s, 0.2, 0.0, 0.4, 1013.0, 0.0, 488.0, 25.0,
                                 0b111111111111)
        elif mid == Msg.AUTOPILOT_VERSION:
            mav.autopilot_version_send(CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC,
                                       0x0011, 1000 + ap.sysid)

    def base_mode(self) -> int:
        ap = self.ap
        mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.armed:
            mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.mode in (Mode.OFFBOARD, Mode.AUTO_LOITER, Mode.AUTO_LAND, Mode.AUTO_TAKEOFF, Mode.AUTO_RTL,
                       Mode.POSCTL):
            mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.mode.is_auto:
            mode |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        return int(mode)

    def system_status(self) -> int:
        if self.ap.counters.failsafes and self.ap.armed and self.ap.mode is not Mode.OFFBOARD:
            return int(mavlink.MAV_STATE_CRITICAL)
        return int(mavlink.MAV_STATE_ACTIVE if self.ap.armed else mavlink.MAV_STATE_STANDBY)
