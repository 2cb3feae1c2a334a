"""The smpc-offboard daemon: its lifecycle, around the flight procedure.

Parts (docs/design.md has the picture): `Daemon` here opens the link, the obstacle feed,
the log and the live view (setup.py), places the vehicle (placement.py), then its main
thread runs the pure flight procedure (procedure.py) through runner.py; the control loop
(loop.py) ticks on its own thread and runs the pure per-tick policy (policy.py), which runs
the SMPC. The link has its receive and heartbeat threads; zenoh calls the feed on its own;
publishing (publisher.py) and the flight log are fed by queues so that the tick stays short.
Everything that happens is an event (events.py): logged for people on stderr, an EVENT line
on stdout for programs, and a record in the flight log.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.app import events as ev
from smpc_offboard.app import realtime
from smpc_offboard.app import setup as parts
from smpc_offboard.app.config import DaemonConfig, controller_with_environment, resolve_mission
from smpc_offboard.app.fleet import FleetSide
from smpc_offboard.app.gate import NoGate, TickGate
from smpc_offboard.app.loop import Clock, ControlLoop, SystemClock
from smpc_offboard.app.placement import place_vehicle
from smpc_offboard.app.policy import ActiveFlight, TickOutput, TickPolicy
from smpc_offboard.app.procedure import Phase, Procedure, StartFlight, phase_event
from smpc_offboard.app.publisher import Publisher
from smpc_offboard.app.runner import ProcedureRunner, TickFlags
from smpc_offboard.app.setup import FlightAbort
from smpc_offboard.contracts.events import Event, ready_line
from smpc_offboard.core import compiled
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.tracking.tracker import ObstacleTracker
from smpc_offboard.io.flightlog import FlightLog
from smpc_offboard.io.mavlink.link import VehicleLink

__all__ = ["Daemon", "FlightAbort", "install_signal_handlers"]

log = logging.getLogger(__name__)


_STDOUT_LOCK = threading.Lock()


def stdout_line(line: str) -> None:
    """One line for programs on stdout, whole: the control loop and the procedure emit from
    their own threads, and print() writes the text and its newline apart (two events once
    shared a line, and a reader missed one)."""
    with _STDOUT_LOCK:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


class Daemon:
    """One run of the daemon. Constructing it opens nothing: run() does."""

    def __init__(self, cfg: DaemonConfig, *, no_arm: bool = False, shadow: bool = False,
                 clock: Clock | None = None, out: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.clock = clock or SystemClock()
        self._out = out or stdout_line
        self.no_arm = no_arm or not cfg.flight.arm
        self.shadow = shadow or cfg.flight.shadow
        self.mission_spec, env = resolve_mission(cfg)
        self.ctl_cfg = controller_with_environment(cfg, env)
        self.tracker = ObstacleTracker(cfg.tracker)
        self.link = VehicleLink(cfg.link)
        self.local_origin_enu_m: np.ndarray | None = None
        self.stop_event = threading.Event()
        self.flags = TickFlags()
        self.procedure = Procedure(cfg.flight, "shadow" if self.shadow else "no_arm" if self.no_arm else "auto")
        self._phase = Phase.CONNECTING
        self._phase_lock = threading.Lock()
        self.policy: TickPolicy | None = None
        self.loop: ControlLoop | None = None
        self._loop_thread: threading.Thread | None = None
        self.feed: Any = None
        self.plans: Any = None      # the other vehicles' plans (io.fleet.PlanFeed), fleet on
        self.fleet: FleetSide | None = None
        self.vehicle_id = ""
        self.session: Any = None
        self.publisher: Publisher | None = None
        self.ros2: Any = None  # the ROS 2 bridge (io/ros2), when [ros2] is enabled
        self.flightlog: FlightLog | None = None
        self.live: Any = None
        self.log_path: Path | None = None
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
        e = phase_event(self.clock.wall(), old, p, why)
        if e is not None:
            self.emit(e)

    def emit(self, e: Event) -> None:
        """An event: logged for people, a line for programs, a record in the flight log."""
        log.log(e.level, e.text)
        self._out(e.line())
        if self.flightlog is not None:
            self.flightlog.write("/smpc/event", e.t, {**e.to_dict(), "text": e.text})

    def request_stop(self) -> None:
        """SIGINT/SIGTERM: the procedure hands over (Hold when flying) and the daemon exits."""
        self.stop_event.set()
        self.flags.wake.set()

    def _on_tick(self, out: TickOutput) -> None:
        """The loop's outputs the procedure acts on (called on the loop's thread): leaving
        OFFBOARD stops the commanding at once, here; the procedure ends the flight after."""
        if out.phase is not None:
            self.exit_reason = out.reason
            self.set_phase(out.phase, out.reason)
        self.flags.on_tick(out)

    # --- setup -----------------------------------------------------------------------------
    def setup(self) -> None:
        cfg, now = self.cfg, self.clock.wall
        sys.setswitchinterval(cfg.loop.gil_switch_interval_ms / 1e3)
        try:  # said now, not after the handshake: the loop claims it when it starts
            realtime.check_required(realtime.SchedRequest.of(cfg.loop))
        except realtime.RealtimeRefused as e:
            raise FlightAbort(2, f"loop.realtime = required: {e}") from None
        self.flightlog, self.log_path = parts.open_flightlog(cfg, now(), self.gate)
        if cfg.viz.foxglove:
            self.live = parts.open_live_view(cfg)
            self.emit(ev.FOXGLOVE(now(), host=self.live.host, port=self.live.port))
        if cfg.zenoh.enabled:  # before the handshake: a bad zenoh config is said at once
            self.session, self.feed = parts.open_zenoh(cfg, self.ctl_cfg, self.tracker, self.gate)
        if cfg.ros2.enabled:  # the ROS 2 graph (docs/ros2.md): its detections into the feed, our outputs out
            self.ros2 = parts.open_ros2(cfg, self.feed, self.link, self.gate, self.emit)
        compiled.warm_up()  # the core's compiled kernels (QP, tracker) loaded now, not in the first tick
        parts.open_link(self.link, cfg)
        if not self.shadow:  # shadow sends no command at all: the vehicle's default rates
            parts.set_telemetry_rates(self.link, cfg, self.emit, now)
        self.local_origin_enu_m = place_vehicle(self.link, cfg, self.clock, shadow=self.shadow,
                                                stopped=self.stop_event.wait, emit=self.emit)
        self.ctl_cfg = parts.with_vehicle_hover(self.link, self.ctl_cfg, self.emit, now)
        self.vehicle_id = vid = cfg.zenoh.vehicle_id or str(self.link.target_system)
        if cfg.zenoh.enabled:
            from smpc_offboard.io.zenoh_feed import Outputs

            self.publisher = Publisher(Outputs(self.session, cfg.zenoh.prefix, vid), self.gate)
            self.publisher.start()
            if cfg.fleet.enabled:   # the others' plans, ours left out (docs/fleet.md)
                self.plans = parts.open_plans(cfg, self.session, vid, self.ctl_cfg, self.gate, self._fleet_event)
        self.flightlog.write("/smpc/meta", now(), {"schema": "smpc.log.meta/1", "mission": self.mission_spec.kind,
                                                   "controller": _jsonable(self.ctl_cfg),
                                                   "sysid": self.link.target_system})
        self._say_ready()
        self._start_loop()

    def _say_ready(self) -> None:
        cfg = self.cfg
        zen = (cfg.zenoh.config_file or cfg.zenoh.listen) if cfg.zenoh.enabled else "off"
        mode = "shadow" if self.shadow else "no-arm" if self.no_arm else "auto"
        self._out(ready_line("smpc-offboard", sysid=self.link.target_system, connection=cfg.link.connection,
                             zenoh=zen, log=self.log_path, mode=mode, signing="on" if self.link.signed else "off"))
        self.emit(ev.READY(self.clock.wall(), sysid=self.link.target_system, connection=cfg.link.connection,
                           zenoh=zen, log=str(self.log_path), mode=mode))

    def _start_loop(self) -> None:
        cfg, flightlog = self.cfg, self.flightlog
        assert flightlog is not None
        p = self.ctl_cfg.params
        if self.plans is not None:
            self.fleet = FleetSide(cfg.fleet, self.vehicle_id, self.ctl_cfg.horizon, self.ctl_cfg.mpc_dt_s)
        self.policy = TickPolicy(cfg.loop, cfg.flight, self.ctl_cfg.hover_thrust_normalized, p.hover_thrust_n,
                                 fleet=self.fleet)
        self.loop = ControlLoop(
            self.policy, self.link, cfg.loop, phase=lambda: self.phase, stopping=self.stop_event.is_set,
            on_output=self._on_tick, emit=self.emit, feed=self.feed, clock=self.clock, shadow=self.shadow,
            record=lambda rec: flightlog.write("/smpc/tick", rec["t"], rec), view=self.live,
            publish=self._publish if self.publisher is not None or self.ros2 is not None else None, gate=self.gate,
            fleet=self.plans)
        try:  # its thread claims real-time scheduling first (realtime.py) and says what it got
            self._loop_thread = self.loop.start()
        except realtime.RealtimeRefused as e:
            raise FlightAbort(2, f"loop.realtime = required: {e}") from None

    def _fleet_event(self, what: str, fields: dict[str, Any]) -> None:
        """What the plan feed says (io.fleet.PlanFeed.on_event), as the daemon's events."""
        t = self.clock.wall()
        if what == "heard":
            self.emit(ev.NEIGHBOUR_HEARD(t, **fields))
        elif what == "lost":
            self.emit(ev.NEIGHBOUR_LOST(t, **fields))
        else:
            why = ("its clock is ahead of ours by more than the bound" if what == "clock_ahead"
                   else "its plans arrive later than the bound: the network is that slow or the clocks differ more")
            self.emit(ev.NEIGHBOUR_CLOCK(t, why=why, **fields))

    def _publish(self, what: str, payload: bytes) -> None:
        """The loop's outputs (never blocking the tick): to the native publisher, and to ROS 2."""
        if self.ros2 is not None:
            self.ros2.offer(what, payload)
        if self.publisher is not None:
            self.publisher.offer(what, payload)

    def start_flight(self, start: StartFlight) -> None:
        """The procedure's word: the mission from where the vehicle is, a new controller."""
        assert self.policy is not None
        mission = Mission(self.mission_spec, start.state.pos_enu_m)
        self.policy.start_flight(ActiveFlight(mission, SmpcController(self.ctl_cfg, mission), start.ramp_start_mono,
                                        self.clock.wall()))

    # --- the run (main thread) -------------------------------------------------------------
    def run(self) -> int:
        code = 0
        try:
            self.setup()
            runner = ProcedureRunner(self.procedure, self.link, self.feed, self.clock, self.flags, self.stop_event,
                                     emit=self.emit, set_phase=self.set_phase, start_flight=self.start_flight)
            end = runner.run()
            code, self.exit_reason = end.code, end.reason or self.exit_reason
        except FlightAbort as e:
            self.exit_reason = str(e)
            code = e.code
        finally:
            self.shutdown(code)
        return code

    def shutdown(self, code: int = 0) -> None:
        if self.phase.commanding:
            self.set_phase(Phase.PASSIVE, "shutting down")
        if self.loop is not None:
            self.loop.stop()
        if self._loop_thread is not None:
            self._loop_thread.join(2.0)
        if self.feed is not None:
            self.feed.stop()
        if self.plans is not None:
            self.plans.stop()
        if self.publisher is not None:
            self.publisher.stop()
        if self.ros2 is not None:
            self.ros2.close()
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
        flight_s = self.procedure.flight_time_s
        return {
            **stats,
            "ticks": stats.get("ticks", 0), "setpoints_sent": stats.get("setpoints_sent", 0),
            "step_ms_p50": stats.get("step_ms_p50"), "step_ms_p99": stats.get("step_ms_p99"),
            "tick_ms_p50": stats.get("tick_ms_p50"), "tick_ms_p99": stats.get("tick_ms_p99"),
            "goal_reached": self.procedure.goal_wall is not None,
            "flight_time_s": round(flight_s, 2) if flight_s is not None else None,
            "feed": self.feed.stats_dict() if self.feed else None, "link": self.link.stats_dict(),
            "fleet": ({**self.plans.stats_dict(), "vehicle_id": self.vehicle_id,
                       "published": self.fleet.published if self.fleet is not None else 0}
                      if self.plans is not None else None),
            **({"ros2": self.ros2.stats_dict()} if self.ros2 is not None else {}),
            "phase": self.phase.value,
            "exit_code": code, "reason": self.exit_reason, "log": str(self.log_path or ""),
            "log_dropped": self.flightlog.dropped if self.flightlog else 0, "gate_waits": self.gate.waits,
        }


def _jsonable(obj: Any) -> Any:
    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else str(obj)


def install_signal_handlers(d: Daemon) -> None:
    def handler(signum: int, _frame: object) -> None:
        d.emit(ev.SIGNAL(d.clock.wall(), name=signal.Signals(signum).name))
        d.request_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
