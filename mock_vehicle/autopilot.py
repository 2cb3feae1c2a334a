"""The mock's autopilot: PX4's behaviour on every point an offboard client can observe.

Steps with an explicit dt (its own clock is the sum of dts). It takes what the wire would
carry — `on_attitude_target(q_ned_frd, thrust_normalized, type_mask, rates_frd)` and
`command(command_id, params)` — and exposes the true state and the telemetry it would send.
Attitude control as PX4's: quaternion error (with yaw weight) to body-rate setpoint (P),
body-rate PID to normalized torques, a mixer that keeps thrust and roll/pitch ahead of yaw.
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
from . import kernels
from .plant import Airframe, G, Plant, PlantState
from .px4_tables import FORCE_ARM_MAGIC, MODE_FLAG_CUSTOM_MODE_ENABLED, Cmd, LandedState, Mode, Result
from .wind import DrydenWind

F64 = NDArray[np.float64]

# Modes the mock flies itself (no RC here, so the manual ones act as position hold).
SUPPORTED = {Mode.POSCTL, Mode.ALTCTL, Mode.AUTO_LOITER, Mode.AUTO_LAND, Mode.AUTO_TAKEOFF,
             Mode.AUTO_RTL, Mode.OFFBOARD}
OBL_ACTIONS = {0: Mode.POSCTL, 1: Mode.ALTCTL, 2: Mode.POSCTL, 3: Mode.AUTO_RTL, 4: Mode.AUTO_LAND,
               5: Mode.AUTO_LOITER}


class ParamTable(dict[str, float]):
    """PX4's parameters by name; `version` counts the writes, so that values derived from
    them (the inner loops' gain vectors) are rebuilt only after a PARAM_SET or an edit."""

    version = 0

    def __setitem__(self, name: str, value: float) -> None:
        super().__setitem__(name, value)
        self.version += 1

    def update(self, *args: Any, **kwargs: Any) -> None:
        super().update(*args, **kwargs)
        self.version += 1


def default_params(af: Airframe, sysid: int) -> dict[str, float]:
    return {
        "MPC_THR_HOVER": af.hover_command(), "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0,
        "COM_DISARM_LAND": 2.0, "COM_RCL_EXCEPT": 4, "COM_RC_IN_MODE": 1, "MIS_TAKEOFF_ALT": 2.5,
        "MPC_LAND_SPEED": 0.7, "MPC_XY_VEL_MAX": 5.0, "MPC_Z_VEL_MAX_UP": 2.0,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4,
        "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003,
        "MC_PITCHRATE_P": 0.15, "MC_PITCHRATE_I": 0.2, "MC_PITCHRATE_D": 0.003,
        "MC_YAWRATE_P": 0.2, "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0,
        "MC_ROLLRATE_MAX": 220.0, "MC_PITCHRATE_MAX": 220.0, "MC_YAWRATE_MAX": 200.0,
        "THR_MDL_FAC": 0.0, "SIH_MASS": af.mass_kg, "SIH_T_MAX": af.rotor_max_thrust_n,
        "SIH_L_ROLL": float(np.max(np.abs(af.rotor_pos_flu_m))), "MAV_SYS_ID": sysid, "MAV_TYPE": 2,
        "SYS_AUTOSTART": 10040,
    }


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


class Autopilot:
    """PX4-like flight stack over a Plant. No clock, no socket."""

    def __init__(self, scenario: Scenario, *, seed: int = 0, sysid: int = 1, rate_hz: float = 250.0,
                 wind: bool = False, sensor_noise: bool = False, origin_at_start: bool = False,
                 legacy_offboard_reject: bool = False) -> None:
        self.af = Airframe.from_spec(scenario.vehicle)
        st = PlantState()
        st.pos_enu_m = np.asarray(scenario.vehicle.start_enu_m, float).copy()
        yaw = scenario.vehicle.start_yaw_enu_rad
        st.q_enu_flu = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        self.plant = Plant(self.af, st)
        self.dt = 1.0 / rate_hz
        self.t = 0.0
        self.sysid = sysid
        self.params = ParamTable(default_params(self.af, sysid))
        self._gains_at = -1  # params.version of _gains
        self._gains: tuple[F64, F64, F64] = (np.zeros(3), np.zeros(3), np.zeros((3, 3)))
        self.armed = False
        self.mode = Mode.POSCTL
        self.landed = True
        self.landed_state = LandedState.ON_GROUND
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
        self._pol: deque[float] = deque(maxlen=400)  # proof-of-life stamps
        self._stream_start = -np.inf
        self._last_pol = -np.inf
        self._rate_int = np.zeros(3)
        self._prev_rates = np.zeros(3)  # the body rates at the last step (D term)
        self._hold_pos: F64 = st.pos_enu_m.copy()
        self._hold_yaw = yaw
        self._landed_since = 0.0
        self._thrust_sp = 0.0
        self._q_sp = st.q_enu_flu.copy()
        self._rotor_cmd = np.zeros(4)
        self._takeoff_alt = 0.0
        self._home = st.pos_enu_m.copy()
        self.refused_modes: set[str] = set()  # fault injection (mock-vehicle --refuse-mode)
        self._mixer_for: Airframe | None = None
        self._e_inv = np.zeros((4, 4))
        self._m_max = np.zeros(3)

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
        if command_id == Cmd.NAV_LAND:
            self.set_mode(Mode.AUTO_LAND, "NAV_LAND")
            return Result.ACCEPTED
        if command_id == Cmd.NAV_TAKEOFF:
            if not self.armed:
                return Result.DENIED
            self.set_mode(Mode.AUTO_TAKEOFF, "NAV_TAKEOFF")
            if np.isfinite(raw7) and raw7 > 0:
                self._takeoff_alt = raw7 - self.origin_enu_m[2]
            return Result.ACCEPTED
        if command_id == Cmd.NAV_RETURN_TO_LAUNCH:
            self.set_mode(Mode.AUTO_RTL, "NAV_RETURN_TO_LAUNCH")
            return Result.ACCEPTED
        if command_id == Cmd.NAV_LOITER_UNLIM:
            self.set_mode(Mode.AUTO_LOITER, "NAV_LOITER_UNLIM")
            return Result.ACCEPTED
        return Result.UNSUPPORTED

    def _arm(self, arm: bool, force: bool) -> Result:
        if arm:
            if self.armed:
                return Result.ACCEPTED
            live = self.offboard_signal_ok() if self.legacy_offboard_reject else self.offboard_stream_live()
            if self.mode is Mode.OFFBOARD and not live:
                self.emit(ev.ARMING_REFUSED, why="no offboard setpoint stream")
                return Result.TEMPORARILY_REJECTED
            if not self.landed and not force:
                return Result.DENIED
            self.armed = True
            self._rate_int[:] = 0.0
            self._landed_since = self.t
            self.emit(ev.ARMED)
            return Result.ACCEPTED
        if not self.armed:
            return Result.ACCEPTED
        if not self.landed and not force:
            self.emit(ev.DISARM_REFUSED, why="in flight")
            return Result.TEMPORARILY_REJECTED
        self._disarm("commanded" + (" (forced)" if force else ""))
        return Result.ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.emit(ev.DISARMED, why=why)
        if self.mode in (Mode.AUTO_LAND, Mode.AUTO_RTL, Mode.AUTO_TAKEOFF):
            self.set_mode(Mode.AUTO_LOITER, "landed")

    # --- control ------------------------------------------------------------------------
    def _position_control(self, target_enu: F64, vel_ff: F64, yaw: float) -> tuple[F64, float]:
        st = self.plant.state
        err = target_enu - st.pos_enu_m
        vmax = float(self.params["MPC_XY_VEL_MAX"])
        v_sp = np.clip(0.95 * err, -vmax, vmax) + vel_ff
        v_sp[2] = np.clip(v_sp[2], -1.5, float(self.params["MPC_Z_VEL_MAX_UP"]))
        acc = 1.8 * (v_sp - st.vel_enu_m_s)
        acc[:2] = np.clip(acc[:2], -4.0, 4.0)
        acc[2] = np.clip(acc[2], -3.0, 4.0)
        f = acc + np.array([0.0, 0.0, G])
        zb = f / np.linalg.norm(f)
        # limit tilt to 35 deg
        tilt = np.arccos(np.clip(zb[2], -1, 1))
        if tilt > np.deg2rad(35):
            h = zb[:2] / max(np.linalg.norm(zb[:2]), 1e-9)
            zb = np.array([*(np.sin(np.deg2rad(35)) * h), np.cos(np.deg2rad(35))])
        xc = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        yb = fr.cross3(zb, xc)
        yb /= np.linalg.norm(yb)
        xb = fr.cross3(yb, zb)
        q = fr.dcm_to_quat(np.column_stack([xb, yb, zb]))
        thrust = self.hover_thrust_normalized * float(f @ zb) / G
        return q, float(np.clip(thrust, 0.0, 1.0))

    def _inner_gains(self) -> tuple[F64, F64, F64]:
        """The attitude P gains, the rate limits (rad/s) and the rate PID gains (rows roll,
        pitch, yaw of P, I, D), from the parameters as they are now."""
        pr = self.params
        if self._gains_at != pr.version:
            axes = ("ROLL", "PITCH", "YAW")
            self._gains = (np.array([float(pr[f"MC_{a}_P"]) for a in axes]),
                           np.array([math.radians(float(pr[f"MC_{a}RATE_MAX"])) for a in axes]),
                           np.array([[float(pr[f"MC_{a}RATE_{term}"]) for term in "PID"] for a in axes]))
            self._gains_at = pr.version
        return self._gains

    def attitude_control(self, q_sp: F64) -> F64:
        """PX4's AttitudeControl: tilt first, yaw weighted; returns the body-rate setpoint
        (kernels.attitude_rates)."""
        p_gains, limits, _ = self._inner_gains()
        return kernels.attitude_rates(self.plant.state.q_enu_flu, np.asarray(q_sp, float),
                                      float(self.params["MC_YAW_WEIGHT"]), p_gains, limits)

    def _rate_control(self, rate_sp: F64, dt: float, thrust: float) -> F64:
        """Body-rate PID (PX4 gains, normalized torque out; kernels.rate_pid)."""
        integrate = not self.landed and thrust > 0.1  # PX4 freezes the integrator on the ground
        return kernels.rate_pid(self.plant.state.rates_flu_rad_s, np.asarray(rate_sp, float), float(dt),
                                integrate, self._inner_gains()[2], self._rate_int, self._prev_rates)

    def _mix(self, thrust: float, torque: F64) -> F64:
        """Normalized collective + torques -> rotor commands; roll/pitch before yaw
        (kernels.mix; the airframe's allocation inverted once)."""
        af = self.af
        fmax = af.rotor_max_thrust_n
        if self._mixer_for is not af:
            arm = float(np.max(np.abs(af.rotor_pos_flu_m)))
            gain = float(np.sqrt(2.0)) if af.layout == "x" else 1.0
            self._m_max = np.array([fmax * arm * gain, fmax * arm * gain, 4 * fmax * af.yaw_moment_coefficient_m])
            self._e_inv = np.ascontiguousarray(np.linalg.pinv(af.effectiveness()), dtype=np.float64)
            self._mixer_for = af
        return kernels.mix(float(thrust), torque, self._m_max, self._e_inv, float(af.rotor_min_thrust_n),
                           float(fmax), float(af.thrust_model_factor))

    # --- the step -----------------------------------------------------------------------
    def step(self, dt: float | None = None) -> None:
        dt = self.dt if dt is None else dt
        st = self.plant.state
        # offboard loss failsafe, checked every autopilot period; disarmed on the ground PX4
        # stays in OFFBOARD without a stream (it gates arming instead)
        if self.mode is Mode.OFFBOARD and self.armed and self.t - self._last_pol > float(self.params["COM_OF_LOSS_T"]):
            act = int(self.params["COM_OBL_RC_ACT"])
            self.counters.failsafes += 1
            self.emit(ev.FAILSAFE, what="offboard lost", gap_s=self.t - self._last_pol, action=act)
            if act in (6, 7):
                self.set_mode(Mode.AUTO_LOITER, "offboard lost")
                if self.armed:
                    self._disarm("offboard lost: terminate" if act == 6 else "offboard lost")
            else:
                self.set_mode(OBL_ACTIONS.get(act, Mode.POSCTL), "offboard lost")
        yaw = self._hold_yaw
        rates_sp: F64 | None = None
        if not self.armed:
            rotor = np.zeros(4)
            self._thrust_sp = 0.0
            self._rate_int[:] = 0.0
        else:
            if self.mode is Mode.OFFBOARD and self._sp is not None:
                sp = self._sp
                thrust = sp.thrust if sp.thrust is not None else 0.0
                if sp.q_enu_flu is not None:
                    q_sp = sp.q_enu_flu
                    rates_sp = self.attitude_control(q_sp)
                elif sp.rates_flu is not None:
                    q_sp = st.q_enu_flu
                    rates_sp = sp.rates_flu
                else:
                    q_sp = st.q_enu_flu
                    rates_sp = np.zeros(3)
            else:
                target = self._hold_pos.copy()
                vff = np.zeros(3)
                if self.mode is Mode.AUTO_LAND:
                    target[2] = st.pos_enu_m[2]
                    vff[2] = -float(self.params["MPC_LAND_SPEED"])
                elif self.mode is Mode.AUTO_TAKEOFF:
                    target[2] = self._takeoff_alt
                    if abs(st.pos_enu_m[2] - self._takeoff_alt) < 0.3:
                        self.set_mode(Mode.AUTO_LOITER, "takeoff complete")
                elif self.mode is Mode.AUTO_RTL:
                    target = np.array([self._home[0], self._home[1], max(st.pos_enu_m[2], self._home[2] + 5)])
                    if np.linalg.norm(st.pos_enu_m[:2] - self._home[:2]) < 1.0:
                        self.set_mode(Mode.AUTO_LAND, "RTL: above home")
                q_sp, thrust = self._position_control(target, vff, yaw)
                rates_sp = self.attitude_control(q_sp)
            self._q_sp, self._thrust_sp = q_sp, thrust
            torque = self._rate_control(rates_sp, dt, thrust)
            rotor = self._mix(thrust, torque)
        self._rotor_cmd = rotor
        if self.wind is not None:
            self.plant.wind_enu_m_s = self.wind.step()
        self.plant.step(dt, rotor)
        self.t += dt
        self._land_detector(dt)

    def _land_detector(self, dt: float) -> None:
        st = self.plant.state
        low_thrust = self._thrust_sp < 0.9 * self.hover_thrust_normalized or not self.armed
        grounded = self.plant.on_ground and low_thrust
        if grounded:
            if not self.landed and self.t - self._landed_since >= 0.3:
                self.landed = True
                self.emit(ev.LANDED)
            if self.landed and self.armed and self.t - self._landed_since >= float(self.params["COM_DISARM_LAND"]):
                if self.params["COM_DISARM_LAND"] > 0 and self.mode is not Mode.OFFBOARD:
                    self._disarm("auto-disarm after landing")
        else:
            self._landed_since = self.t
            if self.landed and st.pos_enu_m[2] > 0.05:
                self.landed = False
                self.emit(ev.IN_AIR)
        if self.landed:
            self.landed_state = LandedState.ON_GROUND
        elif self.mode is Mode.AUTO_LAND:
            self.landed_state = LandedState.LANDING
        elif self.mode is Mode.AUTO_TAKEOFF:
            self.landed_state = LandedState.TAKEOFF
        else:
            self.landed_state = LandedState.IN_AIR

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
                         self.armed, self.mode, self.landed_state, self._thrust_sp,
                         fr.q_enu_flu_to_ned_frd(self._q_sp))

    def lla_of(self, pos_enu_m: F64) -> tuple[float, float, float]:
        """Latitude, longitude, altitude of a world position (what GPS would say)."""
        return fr.enu_to_lla(pos_enu_m, self.world_origin_lla)

    @property
    def home_enu_m(self) -> F64:
        return self._home.copy()
