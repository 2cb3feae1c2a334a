"""The smpc-offboard daemon: its lifecycle and the flight procedure.

Parts (docs/design.md has the picture): `Daemon` here opens the link, the obstacle feed,
the log and the live view, places the vehicle, and moves through the flight's phases
(policy.Phase) on the main thread; the control loop (loop.py) ticks on its own thread and
runs the pure per-tick policy (policy.py), which runs the SMPC (controller.py). The link has
its receive and heartbeat threads; zenoh calls the feed on its own; publishing and the
flight log are fed by queues so that the tick stays short. Everything that happens is an
event (daemon_events.py): logged for people on stderr, an EVENT line on stdout for programs,
and a record in the flight log.
"""

from __future__ import annotations

import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.app import events as ev
from smpc_offboard.app import realtime
from smpc_offboard.app.config import DaemonConfig, controller_with_environment, resolve_mission, world_anchor
from smpc_offboard.app.gate import NoGate, TickGate
from smpc_offboard.app.loop import Clock, ControlLoop, SystemClock
from smpc_offboard.app.policy import Flight, Phase, TickOutput, TickPolicy
from smpc_offboard.contracts import geodesy
from smpc_offboard.contracts.events import Event, ready_line
from smpc_offboard.contracts.types import VehicleState
from smpc_offboard.core import compiled, frames
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.tracking.tracker import ObstacleTracker
from smpc_offboard.io.flightlog import FlightLog
from smpc_offboard.io.mavlink import px4
from smpc_offboard.io.mavlink.config import SigningKeyError
from smpc_offboard.io.mavlink.link import VehicleLink

log = logging.getLogger(__name__)


_STDOUT_LOCK = threading.Lock()


def _stdout_line(line: str) -> None:
    """One line for programs on stdout, whole: the control loop and the procedure emit from
    their own threads, and print() writes the text and its newline apart (two events once
    shared a line, and a reader missed one)."""
    with _STDOUT_LOCK:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


class FlightAbort(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


class Daemon:
    """One run of the daemon. Constructing it opens nothing: run() does."""

    def __init__(self, cfg: DaemonConfig, *, no_arm: bool = False, shadow: bool = False,
                 clock: Clock | None = None, out: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.clock = clock or SystemClock()
        self._out = out or _stdout_line
        self.no_arm = no_arm or not cfg.flight.arm
        self.shadow = shadow or cfg.flight.shadow
        self.mission_spec, env = resolve_mission(cfg)
        self.ctl_cfg = controller_with_environment(cfg, env)
        self.tracker = ObstacleTracker(cfg.tracker)
        self.link = VehicleLink(cfg.link)
        self.local_origin_enu_m: np.ndarray | None = None
        self.stop_event = threading.Event()
        self.goal_event = threading.Event()
        self.stuck_event = threading.Event()
        self._phase = Phase.CONNECTING
        self._phase_lock = threading.Lock()
        self.policy: TickPolicy | None = None
        self.loop: ControlLoop | None = None
        self.goal_wall: float | None = None
        self.t_fly_wall: float | None = None
        self.feed: Any = None
        self.session: Any = None
        self.outputs: Any = None
        self.pub_q: queue.Queue[tuple[str, bytes] | None] = queue.Queue(maxsize=1000)
        self.flightlog: FlightLog | None = None
        self.live: Any = None
        self.log_path: Path | None = None
        self._threads: list[threading.Thread] = []
        self.exit_reason = ""
        self.gate: TickGate | NoGate = TickGate() if cfg.loop.tick_priority else NoGate()

    # --- events and phases -----------------------------------------------------------------
    @property
    def phase(self) -> Phase:
        with self._phase_lock:
            return self._phase

    def set_phase(self, p: Phase, why: str = "") -> None:
        with self._phase_lock:
            old, self._phase = self._phase, p
        if old is not p:
            self.emit(ev.PHASE(self.clock.wall(), old=old.value, new=p.value, why=why,
                               why_text=f": {why}" if why else ""))

    def emit(self, e: Event) -> None:
        """An event: logged for people, a line for programs, a record in the flight log."""
        log.log(e.level, e.text)
        self._out(e.line())
        if self.flightlog is not None:
            self.flightlog.write("/smpc/event", e.t, {**e.to_dict(), "text": e.text})

    def _wait(self, seconds: float) -> bool:
        """Sleep unless stopped; True if a stop was asked for."""
        return self.stop_event.wait(seconds)

    def _on_tick(self, out: TickOutput) -> None:
        """The loop's outputs the procedure acts on (called on the loop's thread)."""
        if out.phase is not None:
            self.exit_reason = out.reason
            self.set_phase(out.phase, out.reason)
        if out.goal_reached:
            self.goal_event.set()
        if out.no_progress:
            self.stuck_event.set()
            self.goal_event.set()  # wakes the procedure, which looks at both

    # --- setup -----------------------------------------------------------------------------
    def setup(self) -> None:
        cfg, now = self.cfg, self.clock.wall
        sys.setswitchinterval(cfg.loop.gil_switch_interval_ms / 1e3)
        try:  # said now, not after the handshake: the loop claims it when it starts
            realtime.check_required(realtime.SchedRequest.of(cfg.loop))
        except realtime.RealtimeRefused as e:
            raise FlightAbort(2, f"loop.realtime = required: {e}") from None
        log_path = Path(cfg.log.path) if cfg.log.path else Path("runs") / _stamp_name(now())
        try:  # said now, not after the handshake: the log must be writable
            log_path.parent.mkdir(parents=True, exist_ok=True)
            with log_path.open("ab"):
                pass
        except OSError as e:
            raise FlightAbort(2, f"log.path: cannot write {log_path}: {e.strerror or e}") from None
        self.flightlog = FlightLog(log_path, cfg.log.scene_hz, self.gate)
        self.flightlog.start()
        self.log_path = log_path
        if cfg.viz.foxglove:
            from smpc_offboard.io.viz import LiveView

            host, _, port = cfg.viz.foxglove.rpartition(":")
            self.live = LiveView(host or "127.0.0.1", int(port), cfg.viz.rate_hz)
            self.live.start()
            self.emit(ev.FOXGLOVE(now(), host=host, port=self.live.port))
        if cfg.zenoh.enabled:  # before the handshake: a bad zenoh config is said at once
            self._open_zenoh()
        compiled.warm_up()  # the core's compiled kernels (QP, tracker) loaded now, not in the first tick
        try:
            self.link.open()
        except SigningKeyError as e:
            raise FlightAbort(2, f"link.signing_key_file: {e}") from None
        except OSError as e:  # an address we cannot bind, a port in use, a serial device missing
            raise FlightAbort(2, f"link.connection {cfg.link.connection}: {e.strerror or e}") from None
        if not self.link.wait_for_vehicle(cfg.link.heartbeat_timeout_s):
            heard = self.link.candidates_heard()
            raise FlightAbort(1, f"no autopilot HEARTBEAT with LOCAL_POSITION_NED from the same address within "
                                 f"{cfg.link.heartbeat_timeout_s:g} s on {cfg.link.connection}"
                                 + (f" (HEARTBEAT only from {', '.join(heard)})" if heard else ""))
        for mid in (px4.MSG_LOCAL_POSITION_NED, px4.MSG_ATTITUDE_QUATERNION):
            if self.shadow:  # shadow sends no command at all: the vehicle's default rates
                break
            r = self.link.set_message_interval(mid, cfg.link.telemetry_rate_hz)
            if r != 0:
                self.emit(ev.MESSAGE_INTERVAL(now(), message_id=mid, result=_result(r)))
        self._place_vehicle()
        hover = self.link.read_param("MPC_THR_HOVER")
        if hover is not None and 0.05 < hover < 0.95:
            self.ctl_cfg = replace(self.ctl_cfg, hover_thrust_normalized=float(hover))
            self.emit(ev.HOVER_THRUST(now(), value=hover))
        else:
            self.emit(ev.HOVER_THRUST_DEFAULT(now(), value=self.ctl_cfg.hover_thrust_normalized))
        if cfg.zenoh.enabled:
            from smpc_offboard.io.zenoh_feed import Outputs

            vid = cfg.zenoh.vehicle_id or str(self.link.target_system)
            self.outputs = Outputs(self.session, cfg.zenoh.prefix, vid)
            self._start_thread("zenoh-pub", self._publisher)
        self.flightlog.write("/smpc/meta", now(), {"schema": "smpc.log.meta/1", "mission": self.mission_spec.kind,
                                                   "controller": _jsonable(self.ctl_cfg),
                                                   "sysid": self.link.target_system})
        zen = (cfg.zenoh.config_file or cfg.zenoh.listen) if cfg.zenoh.enabled else "off"
        mode = "shadow" if self.shadow else "no-arm" if self.no_arm else "auto"
        self._out(ready_line("smpc-offboard", sysid=self.link.target_system, connection=cfg.link.connection,
                             zenoh=zen, log=log_path, mode=mode, signing="on" if self.link.signed else "off"))
        self.emit(ev.READY(now(), sysid=self.link.target_system, connection=cfg.link.connection, zenoh=zen,
                           log=str(log_path), mode=mode))
        p = self.ctl_cfg.params
        self.policy = TickPolicy(cfg.loop, cfg.flight, self.ctl_cfg.hover_thrust_normalized, p.hover_thrust_n)
        flightlog = self.flightlog
        self.loop = ControlLoop(
            self.policy, self.link, cfg.loop, phase=lambda: self.phase, stopping=self.stop_event.is_set,
            on_output=self._on_tick, emit=self.emit, feed=self.feed, clock=self.clock, shadow=self.shadow,
            record=lambda rec: flightlog.write("/smpc/tick", rec["t"], rec),
            view=self.live, publish=self._publish if self.outputs is not None else None, gate=self.gate)
        try:  # its thread claims real-time scheduling first (realtime.py) and says what it got
            self._threads.append(self.loop.start())
        except realtime.RealtimeRefused as e:
            raise FlightAbort(2, f"loop.realtime = required: {e}") from None

    def _open_zenoh(self) -> None:
        cfg = self.cfg
        import zenoh

        from smpc_offboard.io.zenoh_feed import ObstacleFeed, make_config

        try:
            zc = make_config("peer", listen=[cfg.zenoh.listen], file=cfg.zenoh.config_file or None)
            self.session = zenoh.open(zc)
        except Exception as e:  # zenoh raises its own ZError for a bad endpoint or config file
            raise FlightAbort(2, f"zenoh ({cfg.zenoh.config_file or cfg.zenoh.listen}): {e}") from None
        self.feed = ObstacleFeed(self.session, self.tracker, cfg.zenoh.prefix, anchor_lla=world_anchor(cfg),
                                 gate=self.gate, limits=cfg.plausibility, sources=cfg.sources,
                                 box=(self.ctl_cfg.bounds_min_enu_m, self.ctl_cfg.bounds_max_enu_m))
        self.feed.start()

    def _start_thread(self, name: str, fn: Callable[[], None]) -> None:
        th = threading.Thread(target=fn, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _place_vehicle(self) -> None:
        """Where the vehicle's local frame sits in the world: from its GPS_GLOBAL_ORIGIN (or
        HOME_POSITION) when the world has a geodetic anchor, else the configured local origin
        (--local-origin), else refuse (exit 2): a controller that does not know where the
        vehicle is in the world must not fly it among obstacles."""
        fcfg, mono = self.cfg.flight, self.clock.monotonic
        anchor = world_anchor(self.cfg)
        origin: np.ndarray | None = None
        how = ""
        if anchor is not None:
            if not self.shadow:  # shadow sends nothing: wait for what the vehicle streams (HOME_POSITION)
                for mid in (px4.MSG_GPS_GLOBAL_ORIGIN, px4.MSG_HOME_POSITION):
                    self.link.request_message(mid)
            deadline = mono() + fcfg.placement_wait_s
            while origin is None:
                gps, home = self.link.geodetic_reports()
                if gps is not None:
                    origin, how = geodesy.local_origin_from_gps_origin(gps, anchor), "GPS_GLOBAL_ORIGIN"
                elif home is not None and mono() > deadline - fcfg.placement_wait_s / 2:
                    origin = geodesy.local_origin_from_home(home[0], frames.ned_to_enu(home[1]), anchor)
                    how = "HOME_POSITION"
                elif mono() > deadline or self._wait(0.05):
                    break
        if origin is not None and fcfg.local_origin_enu_m is not None:
            off = float(np.linalg.norm(origin - np.asarray(fcfg.local_origin_enu_m)))
            if off > 1.0:
                self.emit(ev.PLACEMENT_DISAGREES(self.clock.wall(), source=how, offset_m=off,
                                                 configured=list(fcfg.local_origin_enu_m)))
        if origin is None and fcfg.local_origin_enu_m is not None:
            origin, how = np.asarray(fcfg.local_origin_enu_m, float), "local_origin_enu_m"
        if origin is None:
            why = ("the world has no geodetic anchor (scenario.world_origin_lla / flight.world_origin_lla)"
                   if anchor is None else f"no GPS_GLOBAL_ORIGIN or HOME_POSITION within {fcfg.placement_wait_s:g} s")
            raise FlightAbort(2, f"pre-arm: REFUSED: cannot place the vehicle in the world: {why}, "
                                 "and no --local-origin given")
        self.link.set_local_origin(origin)
        self.local_origin_enu_m = origin
        self.emit(ev.PLACED(self.clock.wall(), x=origin[0], y=origin[1], z=origin[2], source=how))

    def new_flight(self, state: VehicleState, ramp_start_mono: float | None) -> None:
        assert self.policy is not None
        mission = Mission(self.mission_spec, state.pos_enu_m)
        self.goal_event.clear()
        self.t_fly_wall = self.clock.wall()
        self.policy.start_flight(Flight(mission, SmpcController(self.ctl_cfg, mission), ramp_start_mono,
                                        self.t_fly_wall))

    # --- the flight procedure (main thread) ------------------------------------------------
    def run(self) -> int:
        code = 0
        try:
            self.setup()
            if self.shadow:
                self._shadow()
            elif self.no_arm:
                self._no_arm()
            else:
                self._auto()
        except FlightAbort as e:
            self.exit_reason = str(e)
            code = e.code
        finally:
            if self.stop_event.is_set() and self.phase.commanding:
                code = self._hold_and_exit()
            self.shutdown(code)
        return code

    def _fresh_state(self) -> VehicleState:
        st, age = self.link.state()
        if st is None or age > self.cfg.flight.max_state_age_preflight_s:
            raise FlightAbort(2, f"pre-arm: REFUSED: no fresh local position and attitude (age {age:.2f} s)")
        return st

    def _preflight(self) -> VehicleState:
        fcfg = self.cfg.flight
        st = self._fresh_state()
        mode, armed, _ = self.link.mode()
        if armed:
            raise FlightAbort(2, "pre-arm: REFUSED: the vehicle is already armed (use --no-arm to take over)")
        landed = self.link.landed_state()
        if landed is not None and landed != px4.LANDED_STATE_ON_GROUND:
            raise FlightAbort(2, "pre-arm: REFUSED: the vehicle is not on the ground (use --no-arm)")
        est_flags, battery = self.link.health()
        if est_flags is not None:
            need = 1 | 8  # ESTIMATOR_ATTITUDE, ESTIMATOR_POS_HORIZ_REL
            if (est_flags & need) != need:
                raise FlightAbort(2, f"pre-arm: REFUSED: estimator not ready (flags {est_flags:#x})")
        if battery is not None and 0 <= battery < fcfg.min_battery_percent:
            raise FlightAbort(2, f"pre-arm: REFUSED: battery {battery} % < {fcfg.min_battery_percent} %")
        n_tracks = self.feed.track_count() if self.feed is not None else 0
        if fcfg.require_obstacle_feed and self.feed is not None:
            deadline = self.clock.monotonic() + fcfg.obstacle_feed_wait_s
            while (n_tracks := self.feed.track_count()) == 0:
                if self.clock.monotonic() > deadline:
                    raise FlightAbort(2, f"pre-arm: REFUSED: no valid obstacle detection within "
                                         f"{fcfg.obstacle_feed_wait_s:g} s (flight.require_obstacle_feed)")
                if self._wait(0.1):
                    raise FlightAbort(0, "stopped before arming")
        self.emit(ev.PREFLIGHT_PASSED(self.clock.wall(), mode=mode, tracks=n_tracks))
        return st

    def _confirm(self, what: Callable[[], bool]) -> bool:
        """Wait up to mode_confirm_s for the HEARTBEAT to show what was asked."""
        deadline = self.clock.monotonic() + self.cfg.flight.mode_confirm_s
        while self.clock.monotonic() < deadline:
            if what():
                return True
            if self._wait(0.05) and not self.phase.commanding:
                return False
        return what()

    def _switch_mode(self, name: str) -> bool:
        main, sub = px4.mode_numbers(name)
        for attempt in range(1, self.cfg.flight.mode_retries + 1):
            res = self.link.command(px4.CMD_DO_SET_MODE, px4.MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
            if self._confirm(lambda: self.link.mode()[0] == name):
                self.emit(ev.MODE_CONFIRMED(self.clock.wall(), mode=name, ack=_result(res)))
                return True
            self.emit(ev.MODE_NOT_ENTERED(self.clock.wall(), mode=name, attempt=attempt, ack=_result(res)))
        return False

    def _arm(self) -> bool:
        for attempt in range(1, self.cfg.flight.mode_retries + 1):
            res = self.link.command(px4.CMD_COMPONENT_ARM_DISARM, 1)
            if self._confirm(lambda: self.link.mode()[1]):
                self.emit(ev.ARMED(self.clock.wall(), ack=_result(res)))
                return True
            self.emit(ev.ARMING_NOT_CONFIRMED(self.clock.wall(), attempt=attempt, ack=_result(res)))
        return False

    def _auto(self) -> None:
        fcfg = self.cfg.flight
        st = self._preflight()
        self.set_phase(Phase.STREAM_IDLE, "proof of life at idle thrust")
        if self._wait(fcfg.proof_of_life_s):
            return
        if not self._switch_mode("OFFBOARD"):
            self.set_phase(Phase.PASSIVE)
            raise FlightAbort(3, "mode switch refused: OFFBOARD not entered (see the ACKs above)")
        if self.stop_event.is_set():
            return
        if not self._arm():
            raise FlightAbort(3, "arming refused")
        now_state, _ = self.link.state()
        self.new_flight(now_state or st, self.clock.monotonic())
        self.set_phase(Phase.FLYING, "SMPC in control, thrust ramping up")
        self._fly_to_goal()

    def _fly_to_goal(self) -> None:
        fcfg = self.cfg.flight
        while not self.goal_event.wait(0.1):
            if self.stop_event.is_set():
                return
            if self.phase is Phase.PASSIVE:
                raise FlightAbort(3, self.exit_reason or "the vehicle left OFFBOARD")
        if self.stuck_event.is_set():
            self.set_phase(Phase.EXITING, "no progress along the mission: asking for Hold")
            ok = self._switch_mode("AUTO.LOITER")
            self.set_phase(Phase.PASSIVE, "Hold confirmed" if ok else "Hold NOT confirmed")
            raise FlightAbort(4, f"no progress along the mission for {fcfg.no_progress_timeout_s:g} s: "
                                 f"holding{'' if ok else ' (Hold not confirmed)'}")
        self.goal_wall = self.clock.wall()
        self.emit(ev.GOAL(self.goal_wall, flight_time_s=self.goal_wall - (self.t_fly_wall or self.goal_wall)))
        self.set_phase(Phase.HOLDING, "goal reached")
        if self._wait(fcfg.hold_at_goal_s):
            return
        if self.phase is Phase.PASSIVE:
            raise FlightAbort(3, self.exit_reason or "the vehicle left OFFBOARD")
        if fcfg.land:
            # asked while a level hover streams on (as for Hold): a lost command or ACK then
            # costs a retry, not the vehicle's offboard-loss failsafe (seen with 20 % loss)
            self.set_phase(Phase.EXITING, "asking for AUTO.LAND")
            if not self._switch_mode("AUTO.LAND"):
                raise FlightAbort(3, "AUTO.LAND not confirmed")
            self.set_phase(Phase.LANDING, "AUTO.LAND confirmed: nothing sent")
            deadline = self.clock.monotonic() + fcfg.disarm_timeout_s
            while self.link.mode()[1]:
                if self.clock.monotonic() > deadline:
                    raise FlightAbort(3, "not disarmed after landing")
                if self._wait(0.1):
                    return
            self.emit(ev.LANDED(self.clock.wall()))
        else:
            self.set_phase(Phase.EXITING, "asking for Hold")
            self._switch_mode("AUTO.LOITER")
            self.set_phase(Phase.PASSIVE)
        raise FlightAbort(0, "mission complete")

    def _no_arm(self) -> None:
        self.set_phase(Phase.WAIT_PILOT, "streaming; waiting for a pilot to arm and switch to OFFBOARD")
        while not self._wait(0.05):
            mode, armed, _ = self.link.mode()
            if mode == "OFFBOARD" and armed:
                st, _age = self.link.state()
                if st is None:
                    continue
                self.new_flight(st, None)  # already flying or armed by the pilot: no ramp
                self.set_phase(Phase.FLYING, "pilot switched to OFFBOARD")
                self._fly_to_goal()
                return

    def _shadow(self) -> None:
        st = None
        while st is None and not self._wait(0.1):
            st, _ = self.link.state()
        if st is None:
            return
        self.new_flight(st, None)
        self.set_phase(Phase.SHADOW, "computing, logging and publishing; sending nothing")
        self.stop_event.wait()

    def _hold_and_exit(self) -> int:
        """SIGINT/SIGTERM: ask for Hold (AUTO.LOITER), confirm, exit 0."""
        mode, armed, _ = self.link.mode()
        if not armed or mode != "OFFBOARD":
            self.set_phase(Phase.PASSIVE, "stopped")
            return 0
        self.set_phase(Phase.EXITING, "stop requested: switching to Hold")  # keep streaming meanwhile
        ok = self._switch_mode("AUTO.LOITER")
        self.set_phase(Phase.PASSIVE, "Hold confirmed" if ok else "Hold NOT confirmed")
        return 0 if ok else 3

    def shutdown(self, code: int = 0) -> None:
        if self.phase.commanding:
            self.set_phase(Phase.PASSIVE, "shutting down")
        if self.loop is not None:
            self.loop.stop()
        for th in self._threads:
            if th.name == "control-loop":
                th.join(2.0)
        if self.feed is not None:
            self.feed.stop()
        self.pub_q.put(None)
        if self.outputs is not None:
            try:
                self.outputs.close()
            except Exception as e:  # a closing session must not hide the summary
                log.warning("zenoh close: %s", e)
        if self.session is not None:
            self.session.close()
        self.link.close()
        if self.live is not None:
            self.live.stop()
        now = self.clock.wall()
        self.emit(ev.ENDED(now, severity="error" if code else "info", code=code, reason=self.exit_reason or "stopped"))
        self.emit(ev.SUMMARY(now, **self.summary(code)))
        if self.flightlog:
            self.flightlog.close()

    def summary(self, code: int = 0) -> dict[str, Any]:
        stats = self.loop.stats.summary() if self.loop is not None else {}
        return {
            **stats,
            "ticks": stats.get("ticks", 0), "setpoints_sent": stats.get("setpoints_sent", 0),
            "step_ms_p50": stats.get("step_ms_p50"), "step_ms_p99": stats.get("step_ms_p99"),
            "tick_ms_p50": stats.get("tick_ms_p50"), "tick_ms_p99": stats.get("tick_ms_p99"),
            "goal_reached": self.goal_wall is not None,
            "flight_time_s": round(self.goal_wall - self.t_fly_wall, 2) if self.goal_wall and self.t_fly_wall else None,
            "feed": self.feed.stats_dict() if self.feed else None, "link": self.link.stats_dict(),
            "phase": self.phase.value,
            "exit_code": code, "reason": self.exit_reason, "log": str(self.log_path or ""),
            "log_dropped": self.flightlog.dropped if self.flightlog else 0, "gate_waits": self.gate.waits,
        }

    # --- publishing (its own thread) ---------------------------------------------------------
    def _publish(self, what: str, payload: bytes) -> None:
        try:
            self.pub_q.put_nowait((what, payload))
        except queue.Full:
            pass  # decimation under load: the next one carries newer data

    def _publisher(self) -> None:
        while True:
            item = self.pub_q.get()
            if item is None:
                return
            what, payload = item
            self.gate.wait_idle()
            try:
                getattr(self.outputs, what).put(payload)
            except Exception as e:
                log.warning("zenoh publish %s failed: %s", what, e)


def _result(res: int | None) -> str:
    return "no ACK" if res is None else px4.RESULT_NAMES.get(res, str(res))


def _stamp_name(t_wall: float) -> str:
    return time.strftime("flight-%Y%m%d-%H%M%S.mcap", time.localtime(t_wall))


def _jsonable(obj: Any) -> Any:
    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else str(obj)


def install_signal_handlers(d: Daemon) -> None:
    def handler(signum: int, _frame: object) -> None:
        d.emit(ev.SIGNAL(d.clock.wall(), name=signal.Signals(signum).name))
        d.stop_event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


