"""The smpc-offboard daemon: the flight procedure, the control loop, failsafes, log, outputs.

Threads: the main thread runs the flight procedure and handles signals; the loop thread
ticks at a fixed rate on the monotonic clock (stamps on the wall clock) and sends the
setpoints; the link has its receive and heartbeat threads; zenoh calls the feed on its own;
publishing and the flight log are fed by queues so the tick stays short.
"""

from __future__ import annotations

import json
import logging
import queue
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from . import frames, geodesy, px4, wire
from .config import DaemonConfig, controller_with_environment, resolve_mission, world_anchor
from .controller import SmpcController, StepResult
from .flightlog import FlightLog
from .mavlink_link import VehicleLink
from .missions import Mission
from .tracker import ObstacleTracker
from .types import Setpoint, VehicleState

log = logging.getLogger("smpc_offboard.daemon")

COMMANDING = {"stream_idle", "flying", "holding", "wait_pilot", "exiting"}


class FlightAbort(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code


class Daemon:
    def __init__(self, cfg: DaemonConfig, *, no_arm: bool = False, shadow: bool = False) -> None:
        self.cfg = cfg
        self.no_arm = no_arm or not cfg.flight.arm
        self.shadow = shadow or cfg.flight.shadow
        self.mission_spec, env = resolve_mission(cfg)
        self.ctl_cfg = controller_with_environment(cfg, env)
        self.tracker = ObstacleTracker(cfg.tracker)
        self.link = VehicleLink(cfg.link)
        self.local_origin_enu_m: np.ndarray | None = None
        self.stop_event = threading.Event()
        self.goal_event = threading.Event()
        self.phase = "connecting"
        self.phase_lock = threading.Lock()
        self.controller: SmpcController | None = None
        self.mission: Mission | None = None
        self.t_arm_mono: float | None = None
        self.t_fly_wall: float | None = None
        self.goal_wall: float | None = None
        self.feed: Any = None
        self.session: Any = None
        self.outputs: Any = None
        self.pub_q: queue.Queue[tuple[str, bytes] | None] = queue.Queue(maxsize=1000)
        self.flightlog: FlightLog | None = None
        self.live: Any = None
        self.stats: dict[str, Any] = {"ticks": 0, "overruns": 0, "fallbacks": 0, "stale_events": 0,
                                      "sent": 0, "solve_ms": [], "step_ms": [], "tick_ms": [],
                                      "latency_ms": []}
        self._stale_since: float | None = None
        self._feed_silent = False
        self._stale_logged = False
        self._last_yaw = 0.0
        self._last_result: StepResult | None = None
        self._last_step_ms = float("nan")
        self._threads: list[threading.Thread] = []
        self.exit_reason = ""

    # --- helpers ------------------------------------------------------------------------
    def set_phase(self, p: str, why: str = "") -> None:
        with self.phase_lock:
            old, self.phase = self.phase, p
        if old != p:
            self.event(f"phase {old} -> {p}" + (f": {why}" if why else ""))

    def event(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, text)
        if self.flightlog:
            self.flightlog.write("/smpc/event", time.time(), {"t": time.time(), "text": text})

    def _wait(self, seconds: float) -> bool:
        """Sleep unless stopped; True if a stop was asked for."""
        return self.stop_event.wait(seconds)

    def _level(self, thrust: float) -> tuple[np.ndarray, float]:
        q = np.array([np.cos(self._last_yaw / 2), 0.0, 0.0, np.sin(self._last_yaw / 2)])
        return frames.q_enu_flu_to_ned_frd(q), thrust

    def _send(self, sp: Setpoint | None, level_thrust: float | None = None) -> None:
        if self.shadow:
            return
        if sp is not None:
            rates = None if sp.rates_flu_rad_s is None else frames.flu_to_frd(sp.rates_flu_rad_s)
            self.link.send_attitude_target(frames.q_enu_flu_to_ned_frd(sp.q_enu_flu), sp.thrust_normalized, rates)
        elif level_thrust is not None:
            q, th = self._level(level_thrust)
            self.link.send_attitude_target(q, th)
        self.stats["sent"] += 1

    # --- setup --------------------------------------------------------------------------
    def setup(self) -> None:
        cfg = self.cfg
        log_path = Path(cfg.log.path) if cfg.log.path else Path("runs") / time.strftime("flight-%Y%m%d-%H%M%S.mcap")
        self.flightlog = FlightLog(log_path, cfg.log.scene_hz)
        self.flightlog.start()
        if cfg.viz.foxglove:
            from .viz import LiveView

            host, _, port = cfg.viz.foxglove.rpartition(":")
            self.live = LiveView(host or "127.0.0.1", int(port), cfg.viz.rate_hz)
            self.live.start()
            self.event(f"Foxglove live view on ws://{host}:{self.live.port}")
        self.link.open()
        if not self.link.wait_for_vehicle(cfg.link.heartbeat_timeout_s):
            raise FlightAbort(1, f"no autopilot HEARTBEAT within {cfg.link.heartbeat_timeout_s:g} s on "
                                 f"{cfg.link.connection}")
        for mid in (px4.MSG_LOCAL_POSITION_NED, px4.MSG_ATTITUDE_QUATERNION):
            if self.shadow:  # shadow sends no command at all: the vehicle's default rates
                break
            r = self.link.set_message_interval(mid, cfg.link.telemetry_rate_hz)
            if r != 0:
                self.event(f"SET_MESSAGE_INTERVAL {mid} -> {px4.RESULT_NAMES.get(r, r) if r is not None else 'no ACK'}",
                           logging.WARNING)
        self._place_vehicle()
        hover = self.link.read_param("MPC_THR_HOVER")
        if hover is not None and 0.05 < hover < 0.95:
            self.ctl_cfg = replace(self.ctl_cfg, hover_thrust=float(hover))
            self.event(f"MPC_THR_HOVER = {hover:.4f}")
        else:
            self.event(f"MPC_THR_HOVER not read; using hover_thrust {self.ctl_cfg.hover_thrust}", logging.WARNING)
        if cfg.zenoh.enabled:
            import zenoh

            from .zenoh_io import ObstacleFeed, Outputs, make_config

            zc = make_config("peer", listen=[cfg.zenoh.listen], file=cfg.zenoh.config_file or None)
            self.session = zenoh.open(zc)
            self.feed = ObstacleFeed(self.session, self.tracker, cfg.zenoh.prefix, anchor_lla=world_anchor(cfg))
            self.feed.start()
            vid = cfg.zenoh.vehicle_id or str(self.link.target_system)
            self.outputs = Outputs(self.session, cfg.zenoh.prefix, vid)
            th = threading.Thread(target=self._publisher, name="zenoh-pub", daemon=True)
            th.start()
            self._threads.append(th)
        self.flightlog.write("/smpc/meta", time.time(), {"schema": "smpc.log.meta/1", "mission": self.mission_spec.kind,
                                                          "controller": _jsonable(self.ctl_cfg), "sysid":
                                                          self.link.target_system})
        self.log_path = log_path
        zen = cfg.zenoh.config_file or cfg.zenoh.listen if cfg.zenoh.enabled else "off"
        print(f"READY smpc-offboard sysid={self.link.target_system} connection={cfg.link.connection} "
              f"zenoh={zen} log={log_path} mode={'shadow' if self.shadow else 'no-arm' if self.no_arm else 'auto'}",
              flush=True)
        th = threading.Thread(target=self._loop, name="control-loop", daemon=True)
        th.start()
        self._threads.append(th)

    def _place_vehicle(self) -> None:
        """Where the vehicle's local frame sits in the world: from its GPS_GLOBAL_ORIGIN (or
        HOME_POSITION) when the world has a geodetic anchor, else the configured local origin
        (--local-origin), else refuse (exit 2): a controller that does not know where the
        vehicle is in the world must not fly it among obstacles."""
        fcfg = self.cfg.flight
        anchor = world_anchor(self.cfg)
        origin: np.ndarray | None = None
        how = ""
        if anchor is not None:
            if not self.shadow:  # shadow sends nothing: wait for what the vehicle streams (HOME_POSITION)
                for mid in (px4.MSG_GPS_GLOBAL_ORIGIN, px4.MSG_HOME_POSITION):
                    self.link.request_message(mid)
            deadline = time.monotonic() + fcfg.placement_wait_s
            while origin is None:
                gps, home = self.link.geodetic_reports()
                if gps is not None:
                    origin, how = geodesy.local_origin_from_gps_origin(gps, anchor), "GPS_GLOBAL_ORIGIN"
                elif home is not None and time.monotonic() > deadline - fcfg.placement_wait_s / 2:
                    origin, how = geodesy.local_origin_from_home(home[0], home[1], anchor), "HOME_POSITION"
                elif time.monotonic() > deadline or self._wait(0.05):
                    break
        if origin is not None and fcfg.local_origin_enu_m is not None:
            off = float(np.linalg.norm(origin - np.asarray(fcfg.local_origin_enu_m)))
            if off > 1.0:
                self.event(f"the vehicle's {how} places its origin {off:.1f} m from --local-origin "
                           f"{list(fcfg.local_origin_enu_m)}: using {how}", logging.WARNING)
        if origin is None and fcfg.local_origin_enu_m is not None:
            origin, how = np.asarray(fcfg.local_origin_enu_m, float), "local_origin_enu_m"
        if origin is None:
            why = ("the world has no geodetic anchor (scenario.world_origin_lla / flight.world_origin_lla)"
                   if anchor is None else f"no GPS_GLOBAL_ORIGIN or HOME_POSITION within {fcfg.placement_wait_s:g} s")
            raise FlightAbort(2, f"pre-arm: REFUSED: cannot place the vehicle in the world: {why}, "
                                 "and no --local-origin given")
        self.link.set_local_origin(origin)
        self.local_origin_enu_m = origin
        self.event(f"vehicle placed: local origin at world ENU ({origin[0]:.2f}, {origin[1]:.2f}, {origin[2]:.2f}) "
                   f"m from {how}")

    def new_flight(self, state: VehicleState) -> None:
        self.mission = Mission(self.mission_spec, state.pos_enu_m)
        self.controller = SmpcController(self.ctl_cfg, self.mission)
        self.goal_event.clear()
        self.t_fly_wall = time.time()

    # --- the flight procedure (main thread) ---------------------------------------------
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
            self.event(f"flight ended: {e}", logging.ERROR if e.code else logging.INFO)
            code = e.code
        finally:
            if self.stop_event.is_set() and self.phase in COMMANDING | {"switching"}:
                code = self._hold_and_exit()
            self.shutdown()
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
        with self.link.tel_lock:
            est, sysst = self.link.tel.estimator, self.link.tel.sys_status
        if est is not None:
            need = 1 | 8  # ESTIMATOR_ATTITUDE, ESTIMATOR_POS_HORIZ_REL
            if (int(est.flags) & need) != need:
                raise FlightAbort(2, f"pre-arm: REFUSED: estimator not ready (flags {int(est.flags):#x})")
        if sysst is not None and 0 <= int(sysst.battery_remaining) < fcfg.min_battery_percent:
            raise FlightAbort(2, f"pre-arm: REFUSED: battery {int(sysst.battery_remaining)} % < "
                                 f"{fcfg.min_battery_percent} %")
        if fcfg.require_obstacle_feed and self.feed is not None:
            deadline = time.monotonic() + fcfg.obstacle_feed_wait_s
            while not self.tracker.tracks:
                if time.monotonic() > deadline:
                    raise FlightAbort(2, f"pre-arm: REFUSED: no valid obstacle detection within "
                                         f"{fcfg.obstacle_feed_wait_s:g} s (flight.require_obstacle_feed)")
                if self._wait(0.1):
                    raise FlightAbort(0, "stopped before arming")
        self.event(f"pre-arm checks passed (mode {mode}, {len(self.tracker.tracks)} obstacle tracks)")
        return st

    def _switch_mode(self, name: str) -> bool:
        main, sub = px4.mode_numbers(name)
        fcfg = self.cfg.flight
        for attempt in range(1, fcfg.mode_retries + 1):
            res = self.link.command(px4.CMD_DO_SET_MODE, px4.MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
            deadline = time.monotonic() + fcfg.mode_confirm_s
            while time.monotonic() < deadline:
                if self.link.mode()[0] == name:
                    self.event(f"mode {name} confirmed by HEARTBEAT (ACK {_result(res)})")
                    return True
                time.sleep(0.05)
            self.event(f"mode {name} not entered (attempt {attempt}, ACK "
                       f"{_result(res)})", logging.WARNING)
        return False

    def _arm(self) -> bool:
        fcfg = self.cfg.flight
        for attempt in range(1, fcfg.mode_retries + 1):
            res = self.link.command(px4.CMD_COMPONENT_ARM_DISARM, 1)
            deadline = time.monotonic() + fcfg.mode_confirm_s
            while time.monotonic() < deadline:
                if self.link.mode()[1]:
                    self.event(f"armed, confirmed by HEARTBEAT (ACK {_result(res)})")
                    return True
                time.sleep(0.05)
            self.event(f"arming not confirmed (attempt {attempt}, ACK {res})", logging.WARNING)
        return False

    def _auto(self) -> None:
        fcfg = self.cfg.flight
        st = self._preflight()
        self._last_yaw = _yaw(st)
        self.set_phase("stream_idle", "proof of life at idle thrust")
        if self._wait(fcfg.proof_of_life_s):
            return
        if not self._switch_mode("OFFBOARD"):
            self.set_phase("passive")
            raise FlightAbort(3, "mode switch refused: OFFBOARD not entered (see the ACKs above)")
        if self.stop_event.is_set():
            return
        if not self._arm():
            raise FlightAbort(3, "arming refused")
        now_state, _ = self.link.state()
        self.new_flight(now_state or st)
        self.t_arm_mono = time.monotonic()
        self.set_phase("flying", "SMPC in control, thrust ramping up")
        self._fly_to_goal()

    def _fly_to_goal(self) -> None:
        fcfg = self.cfg.flight
        while not self.goal_event.wait(0.1):
            if self.stop_event.is_set():
                return
            if self.phase == "passive":
                raise FlightAbort(3, self.exit_reason or "the vehicle left OFFBOARD")
        self.goal_wall = time.time()
        self.set_phase("holding", "goal reached")
        if self._wait(fcfg.hold_at_goal_s):
            return
        if self.phase == "passive":
            raise FlightAbort(3, self.exit_reason or "the vehicle left OFFBOARD")
        if fcfg.land:
            self.set_phase("landing", "asking for AUTO.LAND")  # stop commanding first: PX4 lands from any mode
            ok = self._switch_mode("AUTO.LAND")
            if not ok:
                raise FlightAbort(3, "AUTO.LAND not confirmed")
            deadline = time.monotonic() + fcfg.disarm_timeout_s
            while self.link.mode()[1]:
                if time.monotonic() > deadline:
                    raise FlightAbort(3, "not disarmed after landing")
                if self._wait(0.1):
                    return
            self.event("landed and disarmed")
        else:
            self.set_phase("exiting", "asking for Hold")
            self._switch_mode("AUTO.LOITER")
            self.set_phase("passive")
        raise FlightAbort(0, "mission complete")

    def _no_arm(self) -> None:
        self.set_phase("wait_pilot", "streaming; waiting for a pilot to arm and switch to OFFBOARD")
        while not self._wait(0.05):
            mode, armed, _ = self.link.mode()
            if mode == "OFFBOARD" and armed:
                st, age = self.link.state()
                if st is None:
                    continue
                self.new_flight(st)
                self.t_arm_mono = time.monotonic() - self.cfg.flight.ramp_s  # already flying or armed by the pilot
                self.set_phase("flying", "pilot switched to OFFBOARD")
                self._fly_to_goal()
                return

    def _shadow(self) -> None:
        st = None
        while st is None and not self._wait(0.1):
            st, _ = self.link.state()
        if st is None:
            return
        self.new_flight(st)
        self.set_phase("shadow", "computing, logging and publishing; sending nothing")
        while not self._wait(0.2):
            pass

    def _hold_and_exit(self) -> int:
        """SIGINT/SIGTERM: ask for Hold (AUTO.LOITER), confirm, exit 0."""
        mode, armed, _ = self.link.mode()
        if not armed or mode != "OFFBOARD":
            self.set_phase("passive", "stopped")
            return 0
        self.set_phase("exiting", "stop requested: switching to Hold")  # keep streaming meanwhile
        ok = self._switch_mode("AUTO.LOITER")
        self.set_phase("passive", "Hold confirmed" if ok else "Hold NOT confirmed")
        return 0 if ok else 3

    def shutdown(self) -> None:
        with self.phase_lock:
            if self.phase in COMMANDING:
                self.phase = "passive"
        self._stop_loop = True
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
        summary = self.summary()
        if self.flightlog:
            now = time.time()
            self.flightlog.write("/smpc/event", now, {"t": now, "text": "summary " + json.dumps(summary)})
            self.flightlog.close()
        print("SUMMARY " + json.dumps(summary), flush=True)

    def summary(self) -> dict[str, Any]:
        s = self.stats

        def pct(key: str, q: float) -> float | None:
            v = s[key]
            return round(float(np.percentile(v, q)), 3) if v else None

        return {
            "ticks": s["ticks"], "tick_overruns": s["overruns"], "setpoints_sent": s["sent"],
            "fallbacks": s["fallbacks"], "stale_events": s["stale_events"],
            "solve_ms_p50": pct("solve_ms", 50), "solve_ms_p99": pct("solve_ms", 99),
            "step_ms_p50": pct("step_ms", 50), "step_ms_p99": pct("step_ms", 99),
            "tick_ms_p50": pct("tick_ms", 50), "tick_ms_p99": pct("tick_ms", 99),
            "latency_ms_p50": pct("latency_ms", 50), "latency_ms_p99": pct("latency_ms", 99),
            "goal_reached": self.goal_wall is not None,
            "flight_time_s": round(self.goal_wall - self.t_fly_wall, 2) if self.goal_wall and self.t_fly_wall else None,
            "feed": self.feed.stats.as_dict() if self.feed else None, "phase": self.phase,
            "reason": self.exit_reason, "log": str(getattr(self, "log_path", "")),
            "log_dropped": self.flightlog.dropped if self.flightlog else 0,
        }

    # --- the loop (its own thread) ------------------------------------------------------
    _stop_loop = False

    def _loop(self) -> None:
        period = 1.0 / self.cfg.loop.rate_hz
        next_t = time.monotonic()
        last_pub = 0.0
        k = 0
        while not self._stop_loop:
            next_t += period
            t0 = time.monotonic()
            try:
                self._tick(k, t0, last_pub)
            except Exception as e:  # never stop the stream on a bug: log and keep the failsafes
                log.exception("tick failed: %s", e)
            if t0 - last_pub >= 1.0 / self.cfg.loop.publish_hz:
                last_pub = t0
            dt = time.monotonic() - t0
            self.stats["ticks"] += 1
            if k > 5:
                self.stats["tick_ms"].append(dt * 1e3)
            wait = next_t - time.monotonic()
            if wait < 0:
                self.stats["overruns"] += 1
                n = self.stats["overruns"]
                if n <= 10 or n % 100 == 0:  # say when and how long, without flooding the log
                    log.warning("tick overrun #%d: %.1f ms (period %.1f ms, step %.2f ms) in phase %s",
                                n, dt * 1e3, period * 1e3, self._last_step_ms, self.phase)
                next_t = time.monotonic()  # re-phase; never send a burst to catch up
            else:
                time.sleep(wait)
            k += 1

    def _speed_scale(self, now_mono: float) -> float:
        f = self.cfg.flight
        if self.feed is None or not self.tracker.tracks:
            return 1.0
        with self.feed.lock:
            last = self.feed.stats.last_accept_mono
        age = now_mono - last
        if age <= f.feed_timeout_s:
            if self._feed_silent:
                self._feed_silent = False
                self.event("obstacle feed back: mission speed restored")
            return 1.0
        if not self._feed_silent:
            self._feed_silent = True
            self.event(f"obstacle feed silent for {age:.1f} s: slowing the mission to a stop", logging.WARNING)
        return float(max(0.0, 1.0 - (age - f.feed_timeout_s) / f.feed_stop_s))

    def _tick(self, k: int, t0: float, last_pub: float) -> None:
        cfg = self.cfg
        phase = self.phase
        st, age = self.link.state()
        fresh = st is not None and age <= cfg.loop.stale_state_s
        if st is not None:
            self._last_yaw = _yaw(st)
        now_w = time.time()
        result: StepResult | None = None
        preds: list[Any] = []
        if phase in ("flying", "holding", "shadow") and fresh and self.controller is not None:
            assert st is not None
            stage_t = self.controller.stage_offsets_s
            if self.feed is not None:
                with self.feed.lock:
                    self.tracker.expire(now_w)
                    preds = self.tracker.predict(now_w, stage_t)
            scale = self._speed_scale(t0)
            t_step = time.perf_counter()
            result = self.controller.step(now_w, st, preds, speed_scale=scale)
            self._last_step_ms = (time.perf_counter() - t_step) * 1e3  # the whole step; the core has no clock
            self._last_result = result
            d = result.diagnostics
            self.stats["solve_ms"].append(d.solve_time_s * 1e3)
            self.stats["step_ms"].append(self._last_step_ms)
            self.stats["fallbacks"] += d.fallback != "none"
            if k % int(2 * cfg.loop.rate_hz) == 0 and phase != "shadow" or (phase == "shadow" and k % 250 == 0):
                near = min((float(np.linalg.norm(st.pos_enu_m[:2] - p.means_enu_m[0]) - p.radius_m) for p in preds),
                           default=float("inf"))
                log.info("status %s pos=(%.1f, %.1f, %.1f) speed=%.1f nearest_clearance=%.2f step_ms=%.2f "
                         "solve_ms=%.3f %s", phase, *st.pos_enu_m, float(np.linalg.norm(st.vel_enu_m_s)), near,
                         self._last_step_ms, d.solve_time_s * 1e3, d.status)
            if (phase == "flying" and self.mission is not None and d.progress_s >= self.mission.duration_s - 1e-6
                    and self.mission.at_goal(st.pos_enu_m)):
                self.goal_event.set()
        # what to send
        if phase in ("flying", "holding"):
            mode, _armed, _ = self.link.mode()
            if mode != "OFFBOARD" and not self.stop_event.is_set():
                self.exit_reason = f"the vehicle left OFFBOARD (now {mode}): stopped commanding"
                self.set_phase("passive", self.exit_reason)
                return
            if not fresh:
                if self._stale_since is None:
                    self._stale_since = t0
                    self.stats["stale_events"] += 1
                    self.event(f"vehicle telemetry stale ({age:.2f} s): level hover for {cfg.loop.stale_hover_s} s",
                               logging.WARNING)
                if t0 - self._stale_since < cfg.loop.stale_hover_s:
                    self._send(None, level_thrust=self.ctl_cfg.hover_thrust)
                elif not self._stale_logged:
                    self._stale_logged = True
                    self.event("stopped commanding: telemetry stale; the autopilot's offboard-loss failsafe takes over",
                               logging.WARNING)
            else:
                if self._stale_since is not None:
                    self.event("telemetry fresh again: resuming")
                self._stale_since, self._stale_logged = None, False
                assert result is not None
                sp = result.setpoint
                if self.t_arm_mono is not None and cfg.flight.ramp_s > 0:
                    f = min(1.0, (t0 - self.t_arm_mono) / cfg.flight.ramp_s)
                    if f < 1.0:
                        idle = cfg.flight.idle_thrust
                        sp = Setpoint(sp.q_enu_flu, sp.thrust_n, idle + f * (sp.thrust_normalized - idle),
                                      sp.rates_flu_rad_s)
                self._send(sp)
                with self.link.tel_lock:
                    recv = self.link.tel.lpn_mono
                self.stats["latency_ms"].append((time.monotonic() - recv) * 1e3)
        elif phase == "stream_idle":
            self._send(None, level_thrust=cfg.flight.idle_thrust)
        elif phase == "exiting":  # a level hover keeps OFFBOARD alive while Hold is requested
            self._send(None, level_thrust=self.ctl_cfg.hover_thrust if st is not None and not st.landed
                       else cfg.flight.idle_thrust)
        elif phase == "wait_pilot":
            in_air = self.link.landed_state() == px4.LANDED_STATE_IN_AIR
            self._send(None, level_thrust=self.ctl_cfg.hover_thrust if in_air else cfg.flight.idle_thrust)
        # log and publish, off the loop thread
        to_log = self.flightlog is not None and k % cfg.loop.log_every == 0
        to_view = self.live is not None and self.live.due(now_w)  # the viewer's rate, not the tick's
        if st is not None and (to_log or to_view):
            rec = self._record(now_w, phase, st, age, result, preds)
            if to_log and self.flightlog is not None:
                self.flightlog.write("/smpc/tick", now_w, rec)
            if to_view:
                self.live.offer(rec)
        if st is not None and self.outputs is not None and t0 - last_pub >= 1.0 / cfg.loop.publish_hz:
            mode, armed, _ = self.link.mode()
            self._publish("state", wire.encode_vehicle_state(now_w, st.pos_enu_m, st.vel_enu_m_s, mode, armed))
            if result is not None:
                self._publish("plan", wire.encode_plan(now_w, result.plan.dt_s, result.plan.positions_enu_m))
            if self.feed is not None:
                with self.feed.lock:
                    snap = self.tracker.snapshot(now_w)
                self._publish("tracks", wire.encode_tracks(now_w, snap))

    def _record(self, t: float, phase: str, st: VehicleState, age: float, r: StepResult | None,
                preds: list[Any]) -> dict[str, Any]:
        rec: dict[str, Any] = {"t": t, "phase": phase, "age_s": round(age, 4),
                               "state": {"pos": st.pos_enu_m, "vel": st.vel_enu_m_s, "q": st.q_enu_flu,
                                         "armed": st.armed, "mode": st.mode}}
        if r is not None:
            d = r.diagnostics
            rec["setpoint"] = {"q": r.setpoint.q_enu_flu, "thrust_n": r.setpoint.thrust_n,
                               "thrust": r.setpoint.thrust_normalized}
            rec["plan"] = np.round(r.plan.positions_enu_m, 3)
            rec["diag"] = {"status": d.status, "ok": d.ok, "iter": d.iterations, "solve_ms": d.solve_time_s * 1e3,
                           "step_ms": round(self._last_step_ms, 4),
                           "fallback": d.fallback, "rows": d.obstacle_rows_active, "slack": d.obstacle_slack_max,
                           "soft": d.soft_slack_max, "progress": d.progress_s, "ref": d.reference_enu_m,
                           "integral": d.integral}
        if self.feed is not None and self.feed.truth:
            rec["truth"] = [{"id": k, "pos": v[0], "r": v[1]} for k, v in list(self.feed.truth.items())]
        if preds:
            pos = st.pos_enu_m[:2]
            rec["tracks"] = [{"id": p.obstacle_id, "r": p.radius_m, "mean": p.means_enu_m[0], "cov": p.covs_enu_m2[0],
                              "clearance": float(np.linalg.norm(pos - p.means_enu_m[0]) - p.radius_m)} for p in preds]
        return rec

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
            try:
                getattr(self.outputs, what).put(payload)
            except Exception as e:
                log.warning("zenoh publish %s failed: %s", what, e)


def _result(res: int | None) -> str:
    return "no ACK" if res is None else px4.RESULT_NAMES.get(res, str(res))


def _yaw(st: VehicleState) -> float:
    r = Rotation.from_quat(frames.wxyz_to_xyzw(st.q_enu_flu)).as_matrix()
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _jsonable(obj: Any) -> Any:
    from dataclasses import asdict, is_dataclass

    return asdict(obj) if is_dataclass(obj) and not isinstance(obj, type) else str(obj)


def install_signal_handlers(d: Daemon) -> None:
    def handler(signum: int, _frame: object) -> None:
        d.event(f"signal {signal.Signals(signum).name}: stopping")
        d.stop_event.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
