"""The daemon's per-tick policy, pure: what the vehicle is told each control tick.

(vehicle state, its age, the vehicle's mode, obstacle predictions, the feed's age, the
flight phase, the time) in -> (setpoint or nothing, the controller's result, events, a
phase change) out. No link, no feed, no clock, no thread: the control loop (loop.py) gathers
the inputs and carries out the outputs; unit tests drive it with made-up inputs and times.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from smpc_offboard.app import events as ev
from smpc_offboard.app.config import FlightConfig, LoopConfig
from smpc_offboard.app.fleet import FleetSide, plan_phase
from smpc_offboard.app.guiding import GuideSchedule
from smpc_offboard.app.procedure import Phase
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import ObstaclePrediction, Setpoint, VehiclePlan, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.controller import SmpcController, StepResult
from smpc_offboard.core.control.guide import GuidePath, GuideRequest
from smpc_offboard.core.control.results import Diagnostics
from smpc_offboard.core.missions import Mission


@dataclass(frozen=True)
class TickInput:
    t_mono: float                       # monotonic s: ages and ramps
    t_wall: float                       # wall s: the controller's and the tracker's time
    phase: Phase
    state: VehicleState | None
    state_age_s: float
    vehicle_mode: str                   # PX4 mode name from the latest HEARTBEAT
    landed_state: int | None            # MAV_LANDED_STATE
    predictions: Sequence[ObstaclePrediction] = ()
    feed_age_s: float | None = None     # since the last accepted detection; None: no feed or no tracks
    stopping: bool = False              # a stop was asked for: the procedure is handing over
    last_step_ms: float = math.nan      # the previous tick's step, for the status event
    guide: GuidePath | None = None      # a guide planned since the last tick (guiding.py), to follow now
    neighbours: Sequence[VehiclePlan] = ()   # the other vehicles' latest plans (io/fleet.py), fleet on


@dataclass(frozen=True)
class TickOutput:
    setpoint: Setpoint | None           # what to send now (None: nothing)
    result: StepResult | None           # the SMPC's step, when it ran
    events: tuple[Event, ...] = ()
    phase: Phase | None = None          # a phase the policy moved to (leaving OFFBOARD -> passive)
    reason: str = ""
    goal_reached: bool = False
    stale_started: bool = False         # telemetry went stale on this tick
    no_progress: bool = False           # flying with no progress (or the way blocked): Hold, with the reason
    guide_request: GuideRequest | None = None   # a guide to plan, outside the tick
    plan: VehiclePlan | None = None     # this vehicle's plan to publish for the others (fleet on)


@dataclass
class PolicyMemory:
    stale_since: float | None = None
    stale_told: bool = False
    feed_silent: bool = False
    last_status_mono: float = -math.inf
    yaw_enu_rad: float = 0.0
    failing: int = 0                      # consecutive ticks the QP failed
    best_progress_s: float = -math.inf    # the mission's progress, and when it last grew
    best_progress_mono: float | None = None
    stuck_told: bool = False
    risk_told: bool = False   # risk = flight: the budget's overspend said


@dataclass
class ActiveFlight:
    """One flight's controller and mission, and when its thrust ramp started."""

    mission: Mission
    controller: SmpcController
    ramp_start_mono: float | None = None
    t_start_wall: float = 0.0


LANDED_STATE_IN_AIR = 2  # MAV_LANDED_STATE_IN_AIR (MAVLink's common enum)


class TickPolicy:
    STATUS_EVERY_S = 2.0

    def __init__(self, loop: LoopConfig, flight: FlightConfig, hover_thrust_normalized: float,
                 hover_thrust_n: float, fleet: FleetSide | None = None) -> None:
        self.loop, self.flight_cfg, self.fleet = loop, flight, fleet
        self.hover_thrust_normalized, self.hover_thrust_n = hover_thrust_normalized, hover_thrust_n
        self.flight: ActiveFlight | None = None
        self.mem = PolicyMemory()
        self.guides = GuideSchedule(flight.blocked_hold_s)

    def start_flight(self, flight: ActiveFlight) -> None:
        self.flight = flight
        self.guides = GuideSchedule(self.flight_cfg.blocked_hold_s)

    def level(self, thrust_normalized: float) -> Setpoint:
        """A level attitude at the vehicle's latest yaw, at this thrust."""
        return Setpoint(frames.level_q_enu_flu(self.mem.yaw_enu_rad),
                        thrust_normalized / self.hover_thrust_normalized * self.hover_thrust_n, thrust_normalized)

    def speed_scale(self, t: float, feed_age_s: float | None) -> tuple[float, list[Event]]:
        """The mission's speed for a silent obstacle feed: 1 while fresh, down to 0 over
        feed_stop_s once silent for feed_timeout_s."""
        f, mem = self.flight_cfg, self.mem
        if feed_age_s is None:
            return 1.0, []
        if feed_age_s <= f.feed_timeout_s:
            if mem.feed_silent:
                mem.feed_silent = False
                return 1.0, [ev.FEED_BACK(t)]
            return 1.0, []
        out = []
        if not mem.feed_silent:
            mem.feed_silent = True
            out.append(ev.FEED_SILENT(t, age_s=feed_age_s))
        return float(max(0.0, 1.0 - (feed_age_s - f.feed_timeout_s) / f.feed_stop_s)), out

    def tick(self, inp: TickInput) -> TickOutput:
        st, phase, fl = inp.state, inp.phase, self.flight
        events: list[Event] = []
        fresh = st is not None and inp.state_age_s <= self.loop.stale_state_s
        if st is not None:
            self.mem.yaw_enu_rad = frames.yaw_enu_of(st.q_enu_flu)
        result: StepResult | None = None
        goal, hold, req = False, "", None
        if self.fleet is not None and fresh and st is not None:
            self.fleet.observe(inp.t_wall, st)
        if phase.controlling and fresh and fl is not None and st is not None:
            result, goal, hold, req = self._control(inp, st, fl, events)
        if hold:
            assert result is not None
            out = TickOutput(self._ramped(result.setpoint, inp.t_mono), result, tuple(events), reason=hold,
                             no_progress=True)
        else:
            out = self._command(inp, fresh, result, goal, events)
        plan = self._plan(inp, result) if self.fleet is not None else None
        return replace(out, guide_request=req, plan=plan) if req is not None or plan is not None else out

    def _plan(self, inp: TickInput, result: StepResult | None) -> VehiclePlan | None:
        """The plan to publish now (fleet.plan_hz): the SMPC's, or, armed in the air with no
        SMPC flying it (Hold, landing, a failsafe, shadow), the vehicle coasting at its velocity;
        nothing on the ground or without a fresh state."""
        fs, st = self.fleet, inp.state
        assert fs is not None
        if st is None or inp.state_age_s > self.loop.stale_state_s or not fs.due(inp.t_wall):
            return None
        phase = plan_phase(inp.phase, inp.vehicle_mode)
        if result is not None and inp.phase is not Phase.SHADOW:   # shadow: the SMPC's plan is not flown
            return fs.plan(inp.t_wall, result.plan.positions_enu_m, phase)
        if st.armed and inp.landed_state == LANDED_STATE_IN_AIR:
            return fs.coast(inp.t_wall, st, phase)
        return None

    def _control(self, inp: TickInput, st: VehicleState, fl: ActiveFlight, events: list[Event]
                 ) -> tuple[StepResult, bool, str, GuideRequest | None]:
        """The SMPC's step and what it means: (its result, the goal reached, a reason to hold, a
        guide to plan)."""
        fcfg, mem, phase, t = self.flight_cfg, self.mem, inp.phase, inp.t_wall
        scale, evs = self.speed_scale(t, inp.feed_age_s)
        events += evs
        if inp.guide is not None:
            fl.controller.follow_guide(inp.guide)
        preds = inp.predictions
        if self.fleet is not None and inp.neighbours:   # the other vehicles: obstacles of source "vehicle"
            preds = [*preds, *self.fleet.neighbours(inp.neighbours, t, fl.controller.stage_offsets_s, st)]
            inp = replace(inp, predictions=preds)
        result = fl.controller.step(t, st, preds, speed_scale=scale)
        if self.fleet is not None:
            self.fleet.solved(t, result.plan.positions_enu_m)
        d = result.diagnostics
        if inp.t_mono - mem.last_status_mono >= self.STATUS_EVERY_S:
            mem.last_status_mono = inp.t_mono
            events.append(self._status(t, phase, st, inp, d))
        goal = (phase is Phase.FLYING and d.progress_s >= fl.mission.duration_s - 1e-6
                and fl.mission.at_goal(st.pos_enu_m))
        events += self.solver_events(t, d.ok, d.status, d.fallback)
        ccfg = fl.controller.cfg
        if ccfg.risk.mode == "flight" and not mem.risk_told and d.risk_spent > ccfg.risk.per_flight:
            mem.risk_told = True
            events.append(ev.RISK_BUDGET_SPENT(t, spent=d.risk_spent, budget=ccfg.risk.per_flight))
        req = self.guides.request(inp.t_mono, t, fl.controller, st, inp.predictions)
        evs, hold = self.guides.watch(inp.t_mono, t, d)
        events += evs
        if phase is not Phase.FLYING or goal or mem.stuck_told:
            return result, goal, "", req
        if not hold and self._stuck(inp.t_mono, d.progress_s):
            events.append(ev.NO_PROGRESS(t, seconds=fcfg.no_progress_timeout_s, progress_s=d.progress_s,
                                         duration_s=fl.mission.duration_s))
            hold = "no progress along the mission"
        mem.stuck_told = bool(hold)
        return result, goal, hold, req

    def _status(self, t: float, phase: Phase, st: VehicleState, inp: TickInput, d: Diagnostics) -> Event:
        pos = st.pos_enu_m
        near = min((float(np.hypot(*(pos[:2] - p.means_enu_m[0])) - p.radius_m) for p in inp.predictions),
                   default=math.inf)
        return ev.STATUS(t, phase=phase.value, x=pos[0], y=pos[1], z=pos[2],
                         speed_m_s=float(np.linalg.norm(st.vel_enu_m_s)), clearance_m=near,
                         step_ms=inp.last_step_ms, solve_ms=d.solve_time_s * 1e3, solver_status=d.status)

    def _command(self, inp: TickInput, fresh: bool, result: StepResult | None, goal: bool,
                 events: list[Event]) -> TickOutput:
        """What is sent in this phase: the SMPC's setpoint, a level hover, idle, or nothing."""
        loop, fcfg, mem, st, phase, t = self.loop, self.flight_cfg, self.mem, inp.state, inp.phase, inp.t_wall
        if phase in (Phase.FLYING, Phase.HOLDING):
            if inp.vehicle_mode != "OFFBOARD" and not inp.stopping:
                why = f"the vehicle left OFFBOARD (now {inp.vehicle_mode}): stopped commanding"
                events.append(ev.LEFT_OFFBOARD(t, mode=inp.vehicle_mode))
                return TickOutput(None, result, tuple(events), Phase.PASSIVE, why, goal)
            if not fresh:
                started = mem.stale_since is None
                if started:
                    mem.stale_since = inp.t_mono
                    events.append(ev.TELEMETRY_STALE(t, age_s=inp.state_age_s, hover_s=loop.stale_hover_s))
                assert mem.stale_since is not None
                if inp.t_mono - mem.stale_since < loop.stale_hover_s:
                    return TickOutput(self.level(self.hover_thrust_normalized), result, tuple(events),
                                      goal_reached=goal, stale_started=started)
                if not mem.stale_told:
                    mem.stale_told = True
                    events.append(ev.STOPPED_COMMANDING(
                        t, why="telemetry stale; the autopilot's offboard-loss failsafe takes over"))
                return TickOutput(None, result, tuple(events), goal_reached=goal, stale_started=started)
            if mem.stale_since is not None:
                events.append(ev.TELEMETRY_FRESH(t))
            mem.stale_since, mem.stale_told = None, False
            assert result is not None
            return TickOutput(self._ramped(result.setpoint, inp.t_mono), result, tuple(events), goal_reached=goal)
        sp: Setpoint | None = None
        if phase is Phase.STREAM_IDLE:
            sp = self.level(fcfg.idle_thrust)
        elif phase is Phase.EXITING:  # a level hover keeps OFFBOARD alive while Hold is asked for
            sp = self.level(self.hover_thrust_normalized if st is not None and not st.landed else fcfg.idle_thrust)
        elif phase is Phase.WAIT_PILOT:
            in_air = inp.landed_state == LANDED_STATE_IN_AIR
            sp = self.level(self.hover_thrust_normalized if in_air else fcfg.idle_thrust)
        return TickOutput(sp, result, tuple(events), goal_reached=goal)

    def solver_events(self, t: float, ok: bool, status: str, fallback: str) -> list[Event]:
        """Repeated QP failures are said (the first, then every 50th), and their end."""
        mem = self.mem
        if ok:
            out = [ev.SOLVER_BACK(t, failures=mem.failing)] if mem.failing >= 1 else []
            mem.failing = 0
            return out
        mem.failing += 1
        if mem.failing == 1 or mem.failing % 50 == 0:
            return [ev.SOLVER_FAILING(t, failures=mem.failing, status=status, fallback=fallback)]
        return []

    def _stuck(self, t_mono: float, progress_s: float) -> bool:
        """No progress along the mission (0.5 s of its time) for no_progress_timeout_s."""
        mem = self.mem
        if mem.best_progress_mono is None or progress_s > mem.best_progress_s + 0.5:
            mem.best_progress_s, mem.best_progress_mono = progress_s, t_mono
            return False
        return t_mono - mem.best_progress_mono > self.flight_cfg.no_progress_timeout_s

    def _ramped(self, sp: Setpoint, t_mono: float) -> Setpoint:
        """After arming, the thrust ramps from idle to the SMPC's over ramp_s."""
        fl, fcfg = self.flight, self.flight_cfg
        if fl is None or fl.ramp_start_mono is None or fcfg.ramp_s <= 0:
            return sp
        f = min(1.0, (t_mono - fl.ramp_start_mono) / fcfg.ramp_s)
        if f >= 1.0:
            return sp
        idle = fcfg.idle_thrust
        return Setpoint(sp.q_enu_flu, sp.thrust_n, idle + f * (sp.thrust_normalized - idle), sp.rates_flu_rad_s)
