"""The vehicle link: MAVLink 2 (common dialect) to PX4 or the mock, pymavlink for every byte.

Policy here, the wire behind a small Transport: `UdpInTransport` owns its socket (bound
where PX4's offboard link sends) and, once the autopilot's HEARTBEAT arrives, answers that
address only (pymavlink's `udpin` would send to every address it ever heard from);
`MavutilTransport` wraps any other pymavlink connection string (serial, tcp, udpout).
The link locks onto the autopilot's system and component id and ignores other systems.
Its own 1 Hz HEARTBEAT comes from a thread the control loop cannot block.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Protocol

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from smpc_offboard.contracts.types import VehicleState  # noqa: E402
from smpc_offboard.core import frames
from smpc_offboard.io.mavlink import px4  # noqa: E402
from smpc_offboard.io.mavlink.codec import new_mavlink, parse_datagram, sign, signing_counts  # noqa: E402
from smpc_offboard.io.mavlink.config import LinkConfig, load_signing_key  # noqa: E402

log = logging.getLogger(__name__)
AUTOPILOT_TYPES_IGNORED = {mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_GENERIC}


Addr = Any  # where a message came from: (host, port) for UDP, None for a point-to-point link


class Transport(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def send(self, buf: bytes) -> None: ...
    def recv(self, timeout_s: float) -> list[tuple[Any, Addr]]: ...
    def lock_peer(self, addr: Addr) -> None: ...
    def sign(self, key: bytes) -> None: ...


class UdpInTransport:
    """Listen on host:port; after lock_peer(addr), talk to that address only and drop
    datagrams from any other (counted as other_peer)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.parser = new_mavlink(None)
        self.peer: tuple[str, int] | None = None
        self.locked = False
        self.last_addr: tuple[str, int] | None = None
        self.stats: Counter[str] = Counter()

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((self.host, self.port))
        self.port = s.getsockname()[1]
        self.sock = s

    def close(self) -> None:
        if self.sock:
            self.sock.close()
            self.sock = None

    def lock_peer(self, addr: Addr) -> None:
        self.peer = addr
        self.locked = True

    def sign(self, key: bytes) -> None:
        sign(self.parser, key)

    def send(self, buf: bytes) -> None:
        if self.sock is None or self.peer is None:
            return
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            self.stats["send_error"] += 1

    def recv(self, timeout_s: float) -> list[tuple[Any, Addr]]:
        if self.sock is None:
            return []
        self.sock.settimeout(timeout_s)
        try:
            data, addr = self.sock.recvfrom(65535)
        except (TimeoutError, BlockingIOError, OSError):
            return []
        if self.locked and addr != self.peer:
            self.stats["other_peer"] += 1
            # parsed with a parser of their own (so as not to upset the peer's signing
            # state), only to tell the link that another autopilot is there
            if self.stats["other_peer"] <= 1000 or self.stats["other_peer"] % 100 == 0:
                good, _ = parse_datagram(self._other_parser(), data)
                return [(m, addr) for m in good if m.get_type() == "HEARTBEAT"]
            return []
        good, bad = parse_datagram(self.parser, data)
        self.stats["bad_data"] += bad
        if good:
            self.last_addr = addr
        return [(m, addr) for m in good]

    def _other_parser(self) -> Any:
        if getattr(self, "_others", None) is None:
            self._others = new_mavlink(None)
        return self._others


class MavutilTransport:
    """Any other pymavlink connection string (serial, tcp, udpout)."""

    def __init__(self, connection: str, baud: int) -> None:
        self.connection, self.baud = connection, baud
        self.conn: Any = None

    def open(self) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(self.connection, baud=self.baud, dialect="common", autoreconnect=True)
        if getattr(self, "_key", None) is not None:
            self.conn.setup_signing(self._key, sign_outgoing=True)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()

    def lock_peer(self, addr: Addr) -> None:
        pass

    def sign(self, key: bytes) -> None:
        self._key = key  # set on the connection when it opens (pymavlink's setup_signing)

    def send(self, buf: bytes) -> None:
        self.conn.write(buf)

    def recv(self, timeout_s: float) -> list[tuple[Any, Addr]]:
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        return [] if m is None or m.get_type() == "BAD_DATA" else [(m, None)]


def transport_for(cfg: LinkConfig) -> Transport:
    c = cfg.connection
    if c.startswith("udpin:") or c.startswith("udp:"):
        host, _, port = c.split(":", 1)[1].rpartition(":")
        return UdpInTransport(host or "0.0.0.0", int(port))
    return MavutilTransport(c, cfg.baud)


@dataclass
class Telemetry:
    """Latest vehicle messages with their monotonic and wall receive times."""

    local_position: Any = None           # LOCAL_POSITION_NED
    local_position_mono: float = -1e9
    local_position_wall: float = 0.0
    attitude: Any = None                 # ATTITUDE_QUATERNION
    attitude_mono: float = -1e9
    heartbeat: Any = None
    heartbeat_mono: float = -1e9
    ext_state: Any = None
    sys_status: Any = None
    estimator: Any = None
    gps_origin: Any = None      # GPS_GLOBAL_ORIGIN: the geodetic position of the local frame's origin
    home: Any = None            # HOME_POSITION
    global_position: Any = None  # GLOBAL_POSITION_INT
    counts: Counter[str] = field(default_factory=Counter)


# the latest of each of these messages, kept as it is
_LATEST = {"EXTENDED_SYS_STATE": "ext_state", "SYS_STATUS": "sys_status", "ESTIMATOR_STATUS": "estimator",
           "GPS_GLOBAL_ORIGIN": "gps_origin", "HOME_POSITION": "home", "GLOBAL_POSITION_INT": "global_position"}


class VehicleLink:
    """Policy of the MAVLink side. Constructing it opens nothing: call open()."""

    def __init__(self, cfg: LinkConfig, local_origin_enu_m: tuple[float, float, float] | None = None,
                 transport: Transport | None = None) -> None:
        self.cfg = cfg
        self.origin = np.zeros(3) if local_origin_enu_m is None else np.asarray(local_origin_enu_m, float)
        self.transport = transport or transport_for(cfg)
        self.mav = new_mavlink(lambda buf: self.transport.send(buf), cfg.source_system, cfg.source_component)
        self.send_lock = threading.Lock()
        self.tel = Telemetry()
        self.tel_lock = threading.Lock()
        self.target_system = cfg.target_system
        self.target_component = 1
        self.autopilot_seen = threading.Event()
        self._acks: dict[int, Any] = {}
        self._params: dict[str, tuple[float, int]] = {}
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.ignored_other_system = 0
        # before the lock: per (address, system), what was heard (an autopilot HEARTBEAT's
        # component, a LOCAL_POSITION_NED); the link locks onto the first with both
        self.candidates: dict[tuple[Addr, int], dict[str, Any]] = {}
        self.peer_addr: Addr = None
        self.other_autopilots: set[tuple[Addr, int]] = set()
        self.statustexts: deque[str] = deque(maxlen=50)  # the vehicle's latest STATUSTEXTs
        self.signed = False
        self.sent_setpoints = 0

    # --- lifecycle ----------------------------------------------------------------------
    def open(self) -> None:
        """Open the transport and start the threads; with a signing key (link.signing_key_file),
        sign what is sent and accept only correctly signed frames (SigningKeyError if the file
        is not a key)."""
        if self.cfg.signing_key_file:
            key = load_signing_key(self.cfg.signing_key_file)
            sign(self.mav, key)
            self.transport.sign(key)
            self.signed = True
        self.transport.open()
        for name, fn in (("mav-rx", self._rx_loop), ("mav-hb", self._hb_loop)):
            th = threading.Thread(target=fn, name=name, daemon=True)
            th.start()
            self._threads.append(th)

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(2.0)
        self.transport.close()

    def stats_dict(self) -> dict[str, Any]:
        """What the link received and refused (for the summary)."""
        tr = getattr(self.transport, "stats", None)
        out: dict[str, Any] = {"ignored_other_system": self.ignored_other_system,
                               "other_autopilots": len(self.other_autopilots),
                               "transport": dict(tr) if tr is not None else {}}
        if self.signed:
            parser = getattr(self.transport, "parser", None)
            if parser is not None:
                out["signing"] = signing_counts(parser)
        return out

    def wait_for_vehicle(self, timeout_s: float) -> bool:
        return self.autopilot_seen.wait(timeout_s)

    # --- receive ------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msgs = self.transport.recv(0.2)
            except Exception as e:  # a broken transport must not kill the thread silently
                log.warning("link receive error: %s", e)
                time.sleep(0.1)
                continue
            for m, addr in msgs:
                try:
                    self._on_message(m, addr)
                except Exception as e:
                    log.warning("error handling %s: %s", m.get_type(), e)

    @staticmethod
    def _is_autopilot_heartbeat(m: Any) -> bool:
        return bool(m.get_type() == "HEARTBEAT" and m.type not in AUTOPILOT_TYPES_IGNORED
                    and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID)

    def _on_message(self, m: Any, addr: Addr = None) -> None:
        t = m.get_type()
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if not self.autopilot_seen.is_set():
            self._consider(m, addr)
            if not self.autopilot_seen.is_set():
                return
        if src != self.target_system or addr != self.peer_addr:
            if self._is_autopilot_heartbeat(m) and (addr, src) not in self.other_autopilots \
                    and len(self.other_autopilots) < 64:  # bounded, whoever sends
                self.other_autopilots.add((addr, src))
                log.warning("another autopilot heard: system %d at %s (locked onto system %d at %s); ignored",
                            src, addr, self.target_system, self.peer_addr)
            self.ignored_other_system += 1
            return
        now_m, now_w = time.monotonic(), time.time()
        with self.tel_lock:
            tel = self.tel
            tel.counts[t] += 1
            if t == "LOCAL_POSITION_NED":
                tel.local_position, tel.local_position_mono, tel.local_position_wall = m, now_m, now_w
            elif t == "ATTITUDE_QUATERNION":
                tel.attitude, tel.attitude_mono = m, now_m
            elif t == "HEARTBEAT" and comp == self.target_component:
                tel.heartbeat, tel.heartbeat_mono = m, now_m
            elif t in _LATEST:
                setattr(tel, _LATEST[t], m)
        if t == "COMMAND_ACK":
            with self._cond:
                self._acks[int(m.command)] = m
                self._cond.notify_all()
        elif t == "PARAM_VALUE":
            with self._cond:
                self._params[m.param_id] = (float(m.param_value), int(m.param_type))
                self._cond.notify_all()
        elif t == "STATUSTEXT":
            text = m.text
            self.statustexts.append(text)
            log.info("vehicle: %s", text)

    def _consider(self, m: Any, addr: Addr) -> None:
        """The lock rule: an autopilot's HEARTBEAT and its LOCAL_POSITION_NED, from the same
        address and system, before anything from it is used (a lone HEARTBEAT from another
        port cannot take the link). With signing, unsigned frames never get this far."""
        src, t = m.get_srcSystem(), m.get_type()
        if self.target_system not in (0, src):
            return
        key = (addr, src)
        if key not in self.candidates:
            if len(self.candidates) >= 64:  # bounded whatever is heard
                return
            self.candidates[key] = {}
        c = self.candidates[key]
        if self._is_autopilot_heartbeat(m):
            c["heartbeat"] = m
            c["component"] = m.get_srcComponent()
        elif t == "LOCAL_POSITION_NED":
            c["position"] = True
        if "heartbeat" in c and c.get("position"):
            hb = c["heartbeat"]
            self.target_system, self.target_component = src, c["component"]
            self.peer_addr = addr
            self.transport.lock_peer(addr)
            others = [k for k, v in self.candidates.items() if k != key and "heartbeat" in v]
            log.info("locked onto autopilot system %d component %d at %s (autopilot %d, type %d)",
                     src, c["component"], addr, hb.autopilot, hb.type)
            for a, sysid in others:
                self.other_autopilots.add((a, sysid))
                log.warning("another autopilot heard before the lock: system %d at %s; ignored", sysid, a)
            self.autopilot_seen.set()

    def candidates_heard(self) -> list[str]:
        """For a failed wait: who sent an autopilot HEARTBEAT without a position, in words."""
        return [f"system {s} at {a}" for (a, s), c in self.candidates.items() if "heartbeat" in c]

    # --- send ---------------------------------------------------------------------------
    def _hb_loop(self) -> None:
        while not self._stop.wait(1.0):
            with self.send_lock:
                self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                        mavlink.MAV_STATE_ACTIVE)

    def send_attitude_target(self, q_ned_frd: np.ndarray, thrust: float, rates_frd: np.ndarray | None = None) -> None:
        """SET_ATTITUDE_TARGET: q of the FRD body in NED (as ATTITUDE_QUATERNION), thrust 0..1."""
        type_mask = 7  # ignore body rates
        r = (0.0, 0.0, 0.0)
        if rates_frd is not None:
            type_mask = 0
            r = (float(rates_frd[0]), float(rates_frd[1]), float(rates_frd[2]))
        tb = int(time.monotonic() * 1000) & 0xFFFFFFFF
        with self.send_lock:
            self.mav.set_attitude_target_send(tb, self.target_system, self.target_component, type_mask,
                                              [float(x) for x in q_ned_frd], *r, float(thrust))
            self.sent_setpoints += 1

    def command(self, cmd: int, *params: float, timeout_s: float | None = None,
                retries: int | None = None) -> int | None:
        """COMMAND_LONG with retries (confirmation incremented); the MAV_RESULT or None."""
        timeout = self.cfg.command_timeout_s if timeout_s is None else timeout_s
        tries = 1 + (self.cfg.command_retries if retries is None else retries)
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for confirmation in range(tries):
            with self._cond:
                self._acks.pop(cmd, None)
            with self.send_lock:
                self.mav.command_long_send(self.target_system, self.target_component, cmd, confirmation, *p)
            deadline = time.monotonic() + timeout
            with self._cond:
                while cmd not in self._acks:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                ack = self._acks.pop(cmd, None)
            if ack is not None:
                return int(ack.result)
        return None

    def read_param(self, name: str, timeout_s: float = 1.0, retries: int = 3) -> float | None:
        """A parameter by name; PX4 sends integers as int32 bits inside the float."""
        for _ in range(retries):
            with self._cond:
                self._params.pop(name, None)
            with self.send_lock:
                self.mav.param_request_read_send(self.target_system, self.target_component, name.encode(), -1)
            deadline = time.monotonic() + timeout_s
            with self._cond:
                while name not in self._params and time.monotonic() < deadline:
                    self._cond.wait(max(0.0, deadline - time.monotonic()))
                got = self._params.get(name)
            if got is not None:
                return px4.param_from_wire(*got)
        return None

    def set_message_interval(self, msg_id: int, hz: float) -> int | None:
        return self.command(px4.CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)

    def request_message(self, msg_id: int) -> int | None:
        """MAV_CMD_REQUEST_MESSAGE: the vehicle sends the message once (and ACKs)."""
        return self.command(px4.CMD_REQUEST_MESSAGE, msg_id)

    def set_local_origin(self, origin_enu_m: tuple[float, float, float] | np.ndarray) -> None:
        """Where the vehicle's local NED origin is in the world (ENU): states are placed by it."""
        with self.tel_lock:
            self.origin = np.asarray(origin_enu_m, float).copy()

    def geodetic_reports(self) -> tuple[tuple[float, float, float] | None,
                                        tuple[tuple[float, float, float], tuple[float, float, float]] | None]:
        """(GPS_GLOBAL_ORIGIN as lat, lon, alt; HOME_POSITION as (lat, lon, alt), local (x, y, z)
        NED), each None until heard."""
        with self.tel_lock:
            go, home = self.tel.gps_origin, self.tel.home
        origin = None if go is None else (go.latitude * 1e-7, go.longitude * 1e-7, go.altitude * 1e-3)
        h = None if home is None else ((home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3),
                                       (float(home.x), float(home.y), float(home.z)))
        return origin, h

    # --- state --------------------------------------------------------------------------
    def mode(self) -> tuple[str, bool, float]:
        """(PX4 mode name, armed, heartbeat age s) from the latest HEARTBEAT."""
        with self.tel_lock:
            hb, t = self.tel.heartbeat, self.tel.heartbeat_mono
        if hb is None:
            return "UNKNOWN", False, float("inf")
        return px4.mode_name(int(hb.custom_mode)), bool(hb.base_mode & px4.MODE_FLAG_SAFETY_ARMED), time.monotonic() - t

    def health(self) -> tuple[int | None, int | None]:
        """(ESTIMATOR_STATUS flags, SYS_STATUS battery remaining %), each None until heard."""
        with self.tel_lock:
            est, sysst = self.tel.estimator, self.tel.sys_status
        return (None if est is None else int(est.flags),
                None if sysst is None else int(sysst.battery_remaining))

    def position_received_mono(self) -> float:
        """When the latest LOCAL_POSITION_NED arrived (monotonic s): the setpoint's latency base."""
        with self.tel_lock:
            return self.tel.local_position_mono

    def landed_state(self) -> int | None:
        with self.tel_lock:
            es = self.tel.ext_state
        return None if es is None else int(es.landed_state)

    def state(self) -> tuple[VehicleState | None, float]:
        """The freshest state in world ENU / FLU, and its age (monotonic seconds)."""
        with self.tel_lock:
            tel = self.tel
            lp, att, lw, origin = tel.local_position, tel.attitude, tel.local_position_wall, self.origin
            lm, am = tel.local_position_mono, tel.attitude_mono
            hb, es = tel.heartbeat, tel.ext_state
        if lp is None or att is None:
            return None, float("inf")
        age = time.monotonic() - min(lm, am)
        pos = frames.local_ned_to_world_enu([lp.x, lp.y, lp.z], origin)  # type: ignore[arg-type]
        vel = frames.ned_to_enu([lp.vx, lp.vy, lp.vz])
        q = frames.q_ned_frd_to_enu_flu([att.q1, att.q2, att.q3, att.q4])
        rates = frames.frd_to_flu([att.rollspeed, att.pitchspeed, att.yawspeed])
        armed = bool(hb.base_mode & px4.MODE_FLAG_SAFETY_ARMED) if hb is not None else False
        mode = px4.mode_name(int(hb.custom_mode)) if hb is not None else "UNKNOWN"
        landed = None if es is None else int(es.landed_state) == px4.LANDED_STATE_ON_GROUND
        try:
            st = VehicleState(lw, pos, vel, q, rates, armed, mode, landed)
        except ValueError as e:
            log.warning("bad vehicle telemetry rejected: %s", e)
            return None, float("inf")
        return st, age
