"""Opening the daemon's parts, each failure said by its key with its exit code (FlightAbort):
the flight log, the live view, the Zenoh session and obstacle feed, the link and the
vehicle's first answers (telemetry rates, MPC_THR_HOVER)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from smpc_offboard.app import events as ev
from smpc_offboard.app.config import DaemonConfig, world_anchor
from smpc_offboard.app.gate import NoGate, TickGate
from smpc_offboard.app.procedure import result_name
from smpc_offboard.contracts.events import Event
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.tracking.tracker import ObstacleTracker
from smpc_offboard.io.flightlog import FlightLog
from smpc_offboard.io.mavlink import px4
from smpc_offboard.io.mavlink.config import SigningKeyError
from smpc_offboard.io.mavlink.link import VehicleLink


class FlightAbort(Exception):
    """The daemon ends here, with this exit code and reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


def stamp_name(t_wall: float) -> str:
    return time.strftime("flight-%Y%m%d-%H%M%S.mcap", time.localtime(t_wall))


def open_flightlog(cfg: DaemonConfig, t_wall: float, gate: TickGate | NoGate) -> tuple[FlightLog, Path]:
    """The flight log, started; said at once (exit 2), not after the handshake, if it cannot be written."""
    path = Path(cfg.log.path) if cfg.log.path else Path("runs") / stamp_name(t_wall)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("ab"):
            pass
    except OSError as e:
        raise FlightAbort(2, f"log.path: cannot write {path}: {e.strerror or e}") from None
    flightlog = FlightLog(path, cfg.log.scene_hz, gate)
    flightlog.start()
    return flightlog, path


def open_live_view(cfg: DaemonConfig) -> Any:
    """The Foxglove live view (viz.foxglove), started."""
    from smpc_offboard.io.viz import LiveView

    host, _, port = cfg.viz.foxglove.rpartition(":")
    live = LiveView(host or "127.0.0.1", int(port), cfg.viz.rate_hz)
    live.start()
    return live


def open_zenoh(cfg: DaemonConfig, ctl_cfg: ControllerConfig, tracker: ObstacleTracker,
               gate: TickGate | NoGate) -> tuple[Any, Any]:
    """(session, obstacle feed), the feed started; a bad endpoint or config file is exit 2."""
    import zenoh

    from smpc_offboard.io.zenoh_feed import ObstacleFeed, make_config

    try:
        zc = make_config("peer", listen=[cfg.zenoh.listen], file=cfg.zenoh.config_file or None)
        session = zenoh.open(zc)
    except Exception as e:  # zenoh raises its own ZError for a bad endpoint or config file
        raise FlightAbort(2, f"zenoh ({cfg.zenoh.config_file or cfg.zenoh.listen}): {e}") from None
    feed = ObstacleFeed(session, tracker, cfg.zenoh.prefix, anchor_lla=world_anchor(cfg), gate=gate,
                        limits=cfg.plausibility, sources=cfg.sources,
                        box=(ctl_cfg.bounds_min_enu_m, ctl_cfg.bounds_max_enu_m))
    feed.start()
    return session, feed


def open_plans(cfg: DaemonConfig, session: Any, vehicle_id: str, ctl_cfg: ControllerConfig,
               gate: TickGate | NoGate, on_event: Callable[[str, dict[str, Any]], None]) -> Any:
    """The other vehicles' plans (io.fleet.PlanFeed), subscribed."""
    from smpc_offboard.io.fleet import PlanFeed

    plans = PlanFeed(session, vehicle_id, cfg.fleet.neighbours, cfg.zenoh.prefix, limits=cfg.plausibility,
                     box=(ctl_cfg.bounds_min_enu_m, ctl_cfg.bounds_max_enu_m), gate=gate, on_event=on_event)
    plans.start()
    return plans


def open_ros2(cfg: DaemonConfig, feed: Any, link: VehicleLink, gate: TickGate | NoGate,
              emit: Callable[[Event], None]) -> Any:
    """The ROS 2 bridge (io/ros2, docs/ros2.md), opened: its detections into the feed, our
    outputs out. No rosbags (the ros2 extra) or no router: exit 2."""
    try:
        from smpc_offboard.io.ros2.bridge import Ros2Bridge
        from smpc_offboard.io.ros2.process import Ros2Process

        kind = Ros2Process if cfg.ros2.isolation == "process" else Ros2Bridge
        bridge = kind(cfg.ros2, feed, vehicle_state=link.state, gate=gate, emit=emit, hardware_id=cfg.link.connection)
        bridge.open()
        return bridge
    except (ImportError, ConnectionError) as e:
        raise FlightAbort(2, str(e)) from None


def open_link(link: VehicleLink, cfg: DaemonConfig) -> None:
    """The link open and locked onto an autopilot (exit 2 for a bad key or address, 1 for no vehicle)."""
    try:
        link.open()
    except SigningKeyError as e:
        raise FlightAbort(2, f"link.signing_key_file: {e}") from None
    except OSError as e:  # an address we cannot bind, a port in use, a serial device missing
        raise FlightAbort(2, f"link.connection {cfg.link.connection}: {e.strerror or e}") from None
    if not link.wait_for_vehicle(cfg.link.heartbeat_timeout_s):
        heard = link.candidates_heard()
        raise FlightAbort(1, f"no autopilot HEARTBEAT with LOCAL_POSITION_NED from the same address within "
                             f"{cfg.link.heartbeat_timeout_s:g} s on {cfg.link.connection}"
                             + (f" (HEARTBEAT only from {', '.join(heard)})" if heard else ""))


def set_telemetry_rates(link: VehicleLink, cfg: DaemonConfig, emit: Callable[[Event], None],
                        now: Callable[[], float]) -> None:
    """LOCAL_POSITION_NED and ATTITUDE_QUATERNION at link.telemetry_rate_hz; a refusal is said."""
    for mid in (px4.MSG_LOCAL_POSITION_NED, px4.MSG_ATTITUDE_QUATERNION):
        r = link.set_message_interval(mid, cfg.link.telemetry_rate_hz)
        if r != 0:
            emit(ev.MESSAGE_INTERVAL(now(), message_id=mid, result=result_name(r)))


def with_vehicle_hover(link: VehicleLink, ctl_cfg: ControllerConfig, emit: Callable[[Event], None],
                       now: Callable[[], float]) -> ControllerConfig:
    """The controller's hover thrust from the vehicle's MPC_THR_HOVER when it gives a sane one."""
    hover = link.read_param("MPC_THR_HOVER")
    if hover is not None and 0.05 < hover < 0.95:
        emit(ev.HOVER_THRUST(now(), value=hover))
        return replace(ctl_cfg, hover_thrust_normalized=float(hover))
    emit(ev.HOVER_THRUST_DEFAULT(now(), value=ctl_cfg.hover_thrust_normalized))
    return ctl_cfg
