"""The mock's autopilot: PX4's behaviour on every point an offboard client can observe.

Steps with an explicit dt (its own clock is the sum of dts). It takes what the wire would
carry — `on_attitude_target(q_ned_frd, thrust_normalized, type_mask, rates_frd)` and
`command(command_id, params)` — and exposes the true state and the telemetry it would send.
Here: the modes, arming, the offboard gate and failsafe, the land detector; the controllers
under them are control.FlightControl's.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.events import Event, EventKind
from smpc_offboard.contracts.scenario import Scenario

from . import events as ev
from . import frames as fr
from .control import FlightControl
from .land_detector import LandDetector
from .params import default_params
from .plant import Airframe, Plant, PlantState
from .px4_tables import FORCE_ARM_MAGIC, MODE_FLAG_CUSTOM_MODE_ENABLED, Cmd, LandedState, Mode, Result
from .wind import DrydenWind

F64 = NDArray[np.float64]

# Modes the mock flies itself (no RC here, so the manual ones act as position hold).
SUPPORTED = {Mode.POSCTL, Mode.ALTCTL, Mode.AUTO_LOITER, Mode.AUTO_LAND, Mode.AUTO_TAKEOFF,
             Mode.AUTO_RTL, Mode.OFFBOARD}
OBL_ACTIONS = {0: Mode.POSCTL, 1: Mode.ALTCTL, 2: Mode.POSCTL, 3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND,
               5: Mode.AUTO_LOITER}


@dataclass
class OffboardSetpoint:
    t: float
    q_enu_flu: F64 | None
    thrust: float | None
    rates_flu: F64 | None


@dataclass
class Telemetry:
    """What the autopilot would report, local NED / body FRD, with sensor noise."""

    t: float
    pos_ned_m: F64
    vel_ned_m_s: F64
    q_ned_frd: F64
    rates_frd_rad_s: F64
    armed: bool
    mode: Mode
    landed_state: LandedState
    thrust_sp: float
    q_sp_ned_frd: F64


@dataclass
class Counters:
    setpoints: int = 0
    setpoints_ignored_not_offboard: int = 0
    setpoints_out_of_range: int = 0
    setpoints_no_proof_of_life: int = 0
    failsafes: int = 0
    commands: int = 0
    # the longest wait between proof-of-life setpoints while armed in OFFBOARD (s): what the
    # offboard-loss failsafe compares with COM_OF_LOSS_T
    max_setpoint_gap_s: float = 0.0
    events: deque[Event] = field(default_factory=lambda: deque(maxlen=1000))  # the latest
    events_total: int = 0


# the navigation commands that put the vehicle in a mode
NAV_MODES: dict[int, Mode] = {Cmd.NAV_LAND: Mode.AUTO_LAND, Cmd.NAV_TAKEOFF: Mode.AUTO_TAKEOFF,
                              Cmd.NAV_RETURN_TO_LAUNCH: Mode.AUTO_RTL, Cmd.NAV_LOITER_UNLIM: Mode.AUTO_LOITER}


class Autopilot:
    """PX4-like flight stack over a Plant. No clock, no socket."""

    def __init__(self, scenario: Scenario, *, seed: int = 0, sysid: int = 1, rate_hz: float = 250.0,
                 wind: bool = False, sensor_noise: bool = False, origin_at_start: bool = False,
                 legacy_offboard_reject: bool = False) -> None:
        self.af = Airframe.from_spec(scenario.vehicle)
        yaw = scenario.vehicle.start_yaw_enu_rad
        st = PlantState(pos_enu_m=np.asarray(scenario.vehicle.start_enu_m, float).copy(),
                        q_enu_flu=np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
        self.plant = Plant(self.af, st)
        self.dt, self.t, self.sysid = 1.0 / rate_hz, 0.0, sysid
        self.params = default_params(self.af, sysid)
        self.control = FlightControl(self.af, self.params)
        self.armed = False
        self.mode = Mode.POSCTL
        self.land = LandDetector()
        self.legacy_offboard_reject = legacy_offboard_reject
        self.origin_enu_m = st.pos_enu_m.copy() if origin_at_start else np.zeros(3)
        # the world on the Earth: the scenario's anchor, or (without one) where PX4 SIH boots
        # put at this vehicle's local origin, as PX4 reports its EKF origin
        anchor = scenario.scenario.world_origin_lla
        if anchor is None:
            anchor = fr.enu_to_lla(-self.origin_enu_m, fr.PX4_SIH_DEFAULT_HOME)
        self.world_origin_lla: tuple[float, float, float] = (float(anchor[0]), float(anchor[1]), float(anchor[2]))
        self.rng = np.random.default_rng(seed)
        self.sensor_noise = sensor_noise
        self.wind = DrydenWind(scenario.wind, self.dt, seed + 1) if (wind or scenario.wind.enabled) else None
        self.counters = Counters()
        self.listeners: list[Callable[[Event], None]] = []  # told of every event as it happens
        self._sp: OffboardSetpoint | None = None
        self._stream_start = self._last_pol = -np.inf
        self._hold_pos, self._hold_yaw, self._home = st.pos_enu_m.copy(), yaw, st.pos_enu_m.copy()
        self._thrust_sp, self._q_sp, self._takeoff_alt = 0.0, st.q_enu_flu.copy(), 0.0
        self.refused_modes: set[str] = set()  # fault injection (mock-vehicle --refuse-mode)

    # --- events -------------------------------------------------------------------------
    def emit(self, kind: EventKind, **fields: Any) -> None:
        """An event at the autopilot's time: kept (the latest 1000) and given to the listeners."""
        ev = kind(self.t, **fields)
        self.counters.events.append(ev)
        self.counters.events_total += 1
        for listener in self.listeners:
            listener(ev)

    @property
    def hover_thrust_normalized(self) -> float:
        return float(self.params["MPC_THR_HOVER"])

    def set_mode(self, mode: Mode, why: str = "") -> None:
        if mode is not self.mode:
            self.emit(ev.MODE, old=self.mode.px4_name, new=mode.px4_name, why=why,
                        why_text=f" ({why})" if why else "")
            self.mode = mode
            self._hold_pos = self.plant.state.pos_enu_m.copy()
            self._hold_yaw = self._yaw()
            if mode is Mode.AUTO_TAKEOFF:
                self._takeoff_alt = self.plant.state.pos_enu_m[2] + float(self.params["MIS_TAKEOFF_ALT"])

    def _yaw(self) -> float:
        r = fr.quat_to_dcm(self.plant.state.q_enu_flu)
        return float(np.arctan2(r[1, 0], r[0, 0]))

    # --- inputs from the wire -----------------------------------------------------------
    def offboard_stream_live(self) -> bool:
        """A proof-of-life setpoint within COM_OF_LOSS_T: what PX4 main asks before arming in
        OFFBOARD (a stream of 0.05 s is enough; measured on SITL, px4-offboard-facts.md)."""
        return self.t - self._last_pol <= float(self.params["COM_OF_LOSS_T"])

    def offboard_signal_ok(self) -> bool:
        """Older PX4's gate for the switch itself: a stream for about 1 s, none older than the
        timeout (--legacy-offboard-reject)."""
        return self.offboard_stream_live() and self.t - self._stream_start >= 1.0

    def on_attitude_target(self, q_ned_frd: F64 | None, thrust_normalized: float, type_mask: int,
                           rates_frd: F64 | None = None) -> bool:
        """A SET_ATTITUDE_TARGET. Returns False when rejected (out of range)."""
        c = self.counters
        c.setpoints += 1
        ign_att, ign_thr = bool(type_mask & 128), bool(type_mask & 64)
        rates_set = rates_frd is not None and not (type_mask & 1) and not (type_mask & 2)
        q = None
        if not ign_att:
            qa = None if q_ned_frd is None else np.asarray(q_ned_frd, float)
            n = float(np.linalg.norm(qa)) if qa is not None and qa.shape == (4,) else math.nan
            if not 0.5 < n < 1.5:  # NaN and inf fail this too
                c.setpoints_out_of_range += 1
                return False
            assert qa is not None
            q = fr.q_ned_frd_to_enu_flu(qa / n)
        if not ign_thr and (not math.isfinite(thrust_normalized) or not -1e-6 <= thrust_normalized <= 1.0 + 1e-6):
            c.setpoints_out_of_range += 1
            return False
        rates = None
        if rates_set and rates_frd is not None:
            if not np.all(np.isfinite(rates_frd)):
                c.setpoints_out_of_range += 1
                return False
            rates = fr.flu_frd(np.asarray(rates_frd, float))
        # PX4 2026 (PR 27627): a setpoint that ignores thrust is not proof of life.
        if (q is not None or rates is not None) and not ign_thr:
            if self.armed and self.mode is Mode.OFFBOARD and np.isfinite(self._last_pol):
                c.max_setpoint_gap_s = max(c.max_setpoint_gap_s, self.t - self._last_pol)
            if self.t - self._last_pol > 0.5:
                self._stream_start = self.t
            self._last_pol = self.t
        else:
            c.setpoints_no_proof_of_life += 1
        prev = self._sp
        self._sp = OffboardSetpoint(self.t, q if q is not None else (prev.q_enu_flu if prev else None),
                                    None if ign_thr else min(max(float(thrust_normalized), 0.0), 1.0),
                                    rates)
        if ign_thr and prev is not None:
            self._sp.thrust = prev.thrust
        if self.mode is not Mode.OFFBOARD:
            c.setpoints_ignored_not_offboard += 1
        return True

    def command(self, command_id: int, params: tuple[float, ...]) -> Result:
        """A COMMAND_LONG / COMMAND_INT; returns the MAV_RESULT."""
        self.counters.commands += 1
        # MAVLink clients (MAVSDK) send NaN for unused parameters: treat as unset (0)
        p = [float(v) if np.isfinite(v) else 0.0 for v in params] + [0.0] * (7 - len(params))
        raw7 = float(params[6]) if len(params) > 6 else float("nan")
        if command_id == Cmd.COMPONENT_ARM_DISARM:
            return self._arm(p[0] >= 0.5, int(round(p[1])) == FORCE_ARM_MAGIC)
        if command_id == Cmd.DO_SET_MODE:
            if not int(p[0]) & MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Result.UNSUPPORTED
            # PX4 casts param2 (main mode) and param3 (sub mode) to uint8.
            main, sub = int(p[1]) & 0xFF, int(p[2]) & 0xFF
            mode = Mode.from_numbers(main, sub)
            if mode is None or mode not in SUPPORTED:
                return Result.DENIED if mode is not None else Result.ACCEPTED
            if mode.px4_name in self.refused_modes:
                self.emit(ev.MODE_REFUSED, mode=mode.px4_name, why="fault injection")
                return Result.DENIED
            # PX4 main enters OFFBOARD with or without a stream and gates arming instead;
            # older PX4 refused the switch itself without about 1 s of stream
            if mode is Mode.OFFBOARD and self.legacy_offboard_reject and not self.offboard_signal_ok():
                self.emit(ev.MODE_REFUSED, mode=mode.px4_name, why="no setpoint stream (proof of life)")
                return Result.TEMPORARILY_REJECTED
            if mode is Mode.AUTO_TAKEOFF and not self.armed:
                return Result.DENIED
            self.set_mode(mode, "commanded")
            return Result.ACCEPTED
        if command_id == Cmd.NAV_TAKEOFF:
            if not self.armed:
                return Result.DENIED
            if np.isfinite(raw7) and raw7 > 0:
                self.set_mode(Mode.AUTO_TAKEOFF, "NAV_TAKEOFF")
                self._takeoff_alt = raw7 - self.origin_enu_m[2]
                return Result.ACCEPTED
        mode = NAV_MODES.get(command_id)
        if mode is None:
            return Result.UNSUPPORTED
        self.set_mode(mode, Cmd(command_id).name)
        return Result.ACCEPTED

    def _arm(self, arm: bool, force: bool) -> Result:
        if arm:
            if self.armed:
                return Result.ACCEPTED
            live = self.offboard_signal_ok() if self.legacy_offboard_reject else self.offboard_stream_live()
            if self.mode is Mode.OFFBOARD and not live:
                self.emit(ev.ARMING_REFUSED, why="no offboard setpoint stream")
                return Result.TEMPORARILY_REJECTED
            if not self.land.landed and not force:
                return Result.DENIED
            self.armed = True
            self.control.reset_integrators()
            self.land.restart(self.t)
            self.emit(ev.ARMED)
            return Result.ACCEPTED
        if not self.armed:
            return Result.ACCEPTED
        if not self.land.landed and not force:
            self.emit(ev.DISARM_REFUSED, why="in flight")
            return Result.TEMPORARILY_REJECTED
        self._disarm("commanded" + (" (forced)" if force else ""))
        return Result.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.emit(ev.DISARMED, why=why)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF):
            self.set_mode(Mode.AUTO_LOITER, "landed")

    # --- the step -----------------------------------------------------------------------
    def step(self, dt: float | None = None) -> None:
        dt = self.dt if dt is None else dt
        self._offboard_loss_check()
        if not self.armed:
            rotor = np.zeros(4)
            self._thrust_sp = 0.0
            self.control.reset_integrators()
        else:
            st = self.plant.state
            if self.mode is Mode.OFFBOARD and self._sp is not None:
                q_sp, thrust, rates_sp = self._offboard_targets(self._sp)
            else:
                yaw = self._hold_yaw  # the heading held before this step's mode change, if any
                q_sp, thrust = self.control.position_hold(st.pos_enu_m, st.vel_enu_m_s, *self._hold_target(), yaw)
                rates_sp = self.control.attitude_rates(st.q_enu_flu, q_sp)
            self._q_sp, self._thrust_sp = q_sp, thrust
            integrate = not self.land.landed and thrust > 0.1  # PX4 freezes the integrators on the ground
            torque = self.control.rate_torques(st.rates_flu_rad_s, rates_sp, dt, integrate)
            rotor = self.control.mix(thrust, torque)
        if self.wind is not None:
            self.plant.wind_enu_m_s = self.wind.step()
        self.plant.step(dt, rotor)
        self.t += dt
        self._land_detector()

    def _offboard_loss_check(self) -> None:
        """PX4's offboard-loss failsafe, checked every autopilot period. Disarmed on the ground
        PX4 stays in OFFBOARD without a stream (it gates arming instead)."""
        if not (self.mode is Mode.OFFBOARD and self.armed
                and self.t - self._last_pol > float(self.params["COM_OF_LOSS_T"])):
            return
        act = int(self.params["COM_OBL_RC_ACT"])
        self.counters.failsafes += 1
        self.emit(ev.FAILSAFE, what="offboard lost", gap_s=self.t - self._last_pol, action=act)
        if act in (6, 7):
            self.set_mode(Mode.AUTO_LOITER, "offboard lost")
            if self.armed:
                self._disarm("offboard lost: terminate" if act == 6 else "offboard lost")
        else:
            self.set_mode(OBL_ACTIONS.get(act, Mode.POSCTL), "offboard lost")

    def _offboard_targets(self, sp: OffboardSetpoint) -> tuple[F64, float, F64]:
        """(attitude setpoint, thrust, body-rate setpoint) of the offboard setpoint: an
        attitude goes through the attitude loop, body rates straight to the rate loop."""
        q = self.plant.state.q_enu_flu
        thrust = sp.thrust if sp.thrust is not None else 0.0
        if sp.q_enu_flu is not None:
            return sp.q_enu_flu, thrust, self.control.attitude_rates(q, sp.q_enu_flu)
        if sp.rates_flu is not None:
            return q, thrust, sp.rates_flu
        return q, thrust, np.zeros(3)

    def _hold_target(self) -> tuple[F64, F64]:
        """(position target, velocity feed-forward) of the mode the autopilot flies itself;
        the AUTO modes move on when their target is reached."""
        pos = self.plant.state.pos_enu_m
        target, vel_ff = self._hold_pos.copy(), np.zeros(3)
        if self.mode is Mode.AUTO_LAND:
            target[2] = pos[2]
            vel_ff[2] = -float(self.params["MPC_LAND_SPEED"])
        elif self.mode is Mode.AUTO_TAKEOFF:
            target[2] = self._takeoff_alt
            if abs(pos[2] - self._takeoff_alt) < 0.3:
                self.set_mode(Mode.AUTO_LOITER, "takeoff complete")
        elif self.mode is Mode.AUTO_RTL:
            target = np.array([self._home[0], self._home[1], max(pos[2], self._home[2] + 5)])
            if np.linalg.norm(pos[:2] - self._home[:2]) < 1.0:
                self.set_mode(Mode.AUTO_LAND, "RTL: above home")
        return target, vel_ff

    def _land_detector(self) -> None:
        low_thrust = self._thrust_sp < 0.9 * self.hover_thrust_normalized or not self.armed
        change = self.land.update(self.t, self.plant.on_ground, low_thrust, float(self.plant.state.pos_enu_m[2]),
                                  self.mode)
        if change is not None:
            self.emit(ev.LANDED if change else ev.IN_AIR)
        disarm_after_s = float(self.params["COM_DISARM_LAND"])
        if (self.land.landed and self.armed and self.plant.on_ground and low_thrust and disarm_after_s > 0
                and self.land.on_ground_for(self.t) >= disarm_after_s and self.mode is not Mode.OFFBOARD):
            self._disarm("auto-disarm after landing")

    # --- outputs ------------------------------------------------------------------------
    @property
    def true_state(self) -> PlantState:
        return self.plant.state

    def telemetry(self) -> Telemetry:
        st = self.plant.state
        pos, vel, q, w = st.pos_enu_m - self.origin_enu_m, st.vel_enu_m_s, st.q_enu_flu, st.rates_flu_rad_s
        if self.sensor_noise:
            pos = pos + self.rng.normal(0, 0.02, 3)
            vel = vel + self.rng.normal(0, 0.05, 3)
            w = w + self.rng.normal(0, 0.01, 3)
            dq = np.array([1.0, *self.rng.normal(0, 0.001, 3)])
            q = fr.quat_mul(q, dq / np.linalg.norm(dq))
        return Telemetry(self.t, fr.enu_ned(pos), fr.enu_ned(vel), fr.q_enu_flu_to_ned_frd(q), fr.flu_frd(w),
                         self.armed, self.mode, self.land.state, self._thrust_sp,
                         fr.q_enu_flu_to_ned_frd(self._q_sp))

    def lla_of(self, pos_enu_m: F64) -> tuple[float, float, float]:
        """Latitude, longitude, altitude of a world position (what GPS would say)."""
        return fr.enu_to_lla(pos_enu_m, self.world_origin_lla)

    @property
    def home_enu_m(self) -> F64:
        return self._home.copy()
