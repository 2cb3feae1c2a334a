"""The flight procedure, pure: from the pre-arm checks to the end of the flight.

Each `Procedure.step` takes what the vehicle and the tick policy report (the time, the mode,
armed, the landed state, the state and its age, the obstacle tracks, the estimator and
battery, the answer to the last command it asked for, the ticks' goal / no progress / left
OFFBOARD, a stop request) and says what to do: a phase to move to, a command to send (a mode
by PX4 name, or arming), when to start the flight (build the mission and the controller now,
ramp the thrust from now), the events to say, and when the procedure is over (an exit code
and its reason). No link, no clock, no thread: the daemon's main thread (runner.py) and the
in-process simulator (tools.sim) carry its outputs out, and unit tests step it with made-up
inputs and times.

The procedure of the daemon (auto): pre-arm checks; a level idle stream for proof_of_life_s;
DO_SET_MODE OFFBOARD, confirmed by the HEARTBEAT's mode within mode_confirm_s (not by the
ACK), up to mode_retries times; arming, confirmed the same way; flying until the goal, no
progress (Hold, exit 4) or leaving OFFBOARD (exit 3); a hold at the goal; AUTO.LAND and the
disarm (or Hold). A stop (SIGINT/SIGTERM) asks for Hold when the vehicle is armed in OFFBOARD
and ends with 0. `no_arm`: streams until a pilot arms and switches to OFFBOARD, then flies.
`shadow`: computes from the first state on, sends nothing, until stopped.
Exit codes: 0 done, 2 refused (pre-arm), 3 mode or arming refused / left OFFBOARD, 4 no
progress (1, no vehicle, is the daemon's setup).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

from smpc_offboard.app import events as ev
from smpc_offboard.app.config import FlightConfig
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import VehicleState
from smpc_offboard.io.mavlink import px4


class Phase(Enum):
    """The flight procedure's phases (the procedure moves through them; the policy acts on them)."""

    CONNECTING = "connecting"      # link, placement, parameters, pre-arm checks: nothing sent
    STREAM_IDLE = "stream_idle"    # proof of life: level at idle thrust, then OFFBOARD and arming
    FLYING = "flying"              # the SMPC in control
    HOLDING = "holding"            # at the goal: the SMPC holds it
    LANDING = "landing"            # AUTO.LAND confirmed: nothing sent
    WAIT_PILOT = "wait_pilot"      # --no-arm: streaming until a pilot arms and switches
    SHADOW = "shadow"              # computing, logging, publishing; nothing sent
    EXITING = "exiting"            # level hover while Hold or AUTO.LAND is asked for
    PASSIVE = "passive"            # nothing sent

    @property
    def commanding(self) -> bool:
        """Setpoints are streamed in this phase."""
        return self in _COMMANDING

    @property
    def controlling(self) -> bool:
        """The SMPC runs in this phase."""
        return self in (Phase.FLYING, Phase.HOLDING, Phase.SHADOW)


_COMMANDING = frozenset({Phase.STREAM_IDLE, Phase.FLYING, Phase.HOLDING, Phase.WAIT_PILOT, Phase.EXITING})
HOLD = "AUTO.LOITER"  # PX4's Hold


def phase_event(t_wall: float, old: Phase, new: Phase, why: str = "") -> Event | None:
    """The PHASE event of a change (None when the phase stays)."""
    if old is new:
        return None
    return ev.PHASE(t_wall, old=old.value, new=new.value, why=why, why_text=f": {why}" if why else "")


@dataclass(frozen=True)
class Command:
    """A command the procedure asks for: a PX4 mode by name (DO_SET_MODE), or arming."""

    kind: Literal["mode", "arm"]
    mode: str = ""


def mavlink_command(c: Command) -> tuple[int, tuple[float, ...]]:
    """(MAV_CMD, params) of a command: small main and sub mode numbers for DO_SET_MODE (PX4
    casts param2 to uint8, so the packed word would be acknowledged and ignored)."""
    if c.kind == "arm":
        return px4.CMD_COMPONENT_ARM_DISARM, (1.0,)
    main, sub = px4.mode_numbers(c.mode)
    return px4.CMD_DO_SET_MODE, (float(px4.MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))


def result_name(res: int | None) -> str:
    """A COMMAND_ACK's result in words ("no ACK" when none came)."""
    return "no ACK" if res is None else px4.RESULT_NAMES.get(res, str(res))


@dataclass(frozen=True)
class Reply:
    """What became of the command the procedure asked for: the ACK's MAV_RESULT, None if none came."""

    result: int | None


@dataclass(frozen=True)
class ProcedureInput:
    t_mono: float                       # monotonic s: deadlines
    t_wall: float                       # wall s: the events' stamps
    state: VehicleState | None
    state_age_s: float
    vehicle_mode: str                   # PX4 mode name from the latest HEARTBEAT
    armed: bool                         # ... and its armed flag
    landed_state: int | None = None     # MAV_LANDED_STATE (EXTENDED_SYS_STATE), None until heard
    estimator_flags: int | None = None  # ESTIMATOR_STATUS.flags, None until heard
    battery_percent: int | None = None  # SYS_STATUS.battery_remaining, None until heard (-1: unknown)
    has_feed: bool = False              # an obstacle feed is open
    track_count: int = 0                # ... and the obstacles it tracks
    reply: Reply | None = None          # the answer to the command of the previous step
    goal: bool = False                  # the ticks: the goal reached (latched since the flight started)
    no_progress: bool = False           # ... no progress for flight.no_progress_timeout_s (latched)
    left_offboard: str | None = None    # ... the policy stopped commanding: the vehicle left OFFBOARD (why)
    stop: bool = False                  # SIGINT/SIGTERM
    hold_reason: str = ""               # why the ticks ask for the Hold (no progress, the way blocked)


@dataclass(frozen=True)
class StartFlight:
    """Build the mission (from this state) and the controller now; ramp the thrust from
    ramp_start_mono (None: no ramp, the vehicle is flown already)."""

    state: VehicleState
    ramp_start_mono: float | None


@dataclass(frozen=True)
class Ending:
    code: int
    reason: str


@dataclass(frozen=True)
class ProcedureOutput:
    """Carried out in this order: the events said, the flight started, the phases moved to,
    the command sent."""

    events: tuple[Event, ...] = ()
    start_flight: StartFlight | None = None
    moves: tuple[tuple[Phase, str], ...] = ()   # (phase, why) in turn; () stays
    command: Command | None = None              # to carry out now; its Reply goes into the next step
    ending: Ending | None = None                # the procedure is over

    @property
    def phase(self) -> Phase | None:
        """The phase moved to (the last), None if it stays."""
        return self.moves[-1][0] if self.moves else None


@dataclass
class _Out:
    """One step's outputs as they are gathered."""

    events: list[Event] = field(default_factory=list)
    start_flight: StartFlight | None = None
    moves: list[tuple[Phase, str]] = field(default_factory=list)
    command: Command | None = None
    ending: Ending | None = None

    def frozen(self) -> ProcedureOutput:
        if not (self.events or self.start_flight or self.moves or self.command or self.ending):
            return _NOTHING  # most steps: one object less for the collector
        return ProcedureOutput(tuple(self.events), self.start_flight, tuple(self.moves), self.command, self.ending)


_NOTHING = ProcedureOutput()


@dataclass
class _Exchange:
    """A command and its confirmation by the HEARTBEAT, with retries; `then` gets whether it
    was confirmed."""

    command: Command
    then: Callable[[bool, ProcedureInput, _Out], None]
    attempt: int = 1
    ack: str = ""
    deadline: float | None = None       # set when the reply came: the HEARTBEAT's time to show it


Kind = Literal["auto", "no_arm", "shadow"]
_Stage = Literal["preflight", "feed_wait", "idle", "exchange", "flying", "holding", "landing", "wait_pilot",
                 "shadow_wait", "shadow", "done"]


class Procedure:
    """The flight procedure as a state machine; step() it (at 20 Hz, and at once when a tick
    latched a flag or a command was answered) and carry out what it says."""

    def __init__(self, flight: FlightConfig, kind: Kind = "auto") -> None:
        self.cfg, self.kind = flight, kind
        self.phase = Phase.CONNECTING
        self.ending: Ending | None = None
        self.flight_start_wall: float | None = None
        self.goal_wall: float | None = None
        first: dict[Kind, _Stage] = {"auto": "preflight", "no_arm": "wait_pilot", "shadow": "shadow_wait"}
        self._stage: _Stage = first[kind]
        self._deadline = 0.0
        self._exchange: _Exchange | None = None
        self._preflight_state: VehicleState | None = None
        self._hold_reason = ""

    @property
    def flight_time_s(self) -> float | None:
        """From the flight's start (arming) to the goal."""
        if self.goal_wall is None or self.flight_start_wall is None:
            return None
        return self.goal_wall - self.flight_start_wall

    def step(self, inp: ProcedureInput) -> ProcedureOutput:
        o = _Out()
        if self.ending is not None:
            return o.frozen()
        if self._exchange is not None:  # a command under way is seen through, stop or not (as PX4 sees it)
            self._step_exchange(inp, o)
        elif inp.stop:
            self._on_stop(inp, o)
        else:
            self._step_stage(inp, o)
        if o.ending is not None and self.phase.commanding:
            self._move(o, Phase.PASSIVE, "shutting down")
        return o.frozen()

    # --- moves -------------------------------------------------------------------------------
    def _move(self, o: _Out, phase: Phase, why: str = "") -> None:
        if phase is not self.phase:
            self.phase = phase
            o.moves.append((phase, why))

    def _end(self, o: _Out, code: int, reason: str) -> None:
        self.ending = o.ending = Ending(code, reason)
        self._stage = "done"

    def _ask(self, o: _Out, command: Command, then: Callable[[bool, ProcedureInput, _Out], None]) -> None:
        self._exchange = _Exchange(command, then)
        self._stage = "exchange"
        o.command = command

    def _start(self, inp: ProcedureInput, o: _Out, state: VehicleState, ramp: bool) -> None:
        o.start_flight = StartFlight(state, inp.t_mono if ramp else None)
        self.flight_start_wall = inp.t_wall
        self._stage = "flying"

    # --- the stages --------------------------------------------------------------------------
    def _step_stage(self, inp: ProcedureInput, o: _Out) -> None:
        f, stage, t = self.cfg, self._stage, inp.t_mono
        if stage in ("preflight", "feed_wait"):
            self._preflight(inp, o)
        elif stage == "idle" and t >= self._deadline:
            self._ask(o, Command("mode", "OFFBOARD"), self._after_offboard)
        elif stage in ("flying", "holding") and inp.left_offboard is not None:
            self._move(o, Phase.PASSIVE, inp.left_offboard)  # said by the policy already (the phase too)
            self._end(o, 3, inp.left_offboard or "the vehicle left OFFBOARD")
        elif stage == "flying":
            self._flying(inp, o)
        elif stage == "holding" and t >= self._deadline:
            if f.land:
                # asked while a level hover streams on (as for Hold): a lost command or ACK then
                # costs a retry, not the vehicle's offboard-loss failsafe (seen with 20 % loss)
                self._move(o, Phase.EXITING, "asking for AUTO.LAND")
                self._ask(o, Command("mode", "AUTO.LAND"), self._after_land)
            else:
                self._move(o, Phase.EXITING, "asking for Hold")
                self._ask(o, Command("mode", HOLD), self._after_hold_at_goal)
        elif stage == "landing":
            if not inp.armed:
                o.events.append(ev.LANDED(inp.t_wall))
                self._end(o, 0, "mission complete")
            elif t > self._deadline:
                self._end(o, 3, "not disarmed after landing")
        elif stage == "wait_pilot":
            self._move(o, Phase.WAIT_PILOT, "streaming; waiting for a pilot to arm and switch to OFFBOARD")
            if inp.vehicle_mode == "OFFBOARD" and inp.armed and inp.state is not None:
                self._start(inp, o, inp.state, ramp=False)  # already flying or armed by the pilot: no ramp
                self._move(o, Phase.FLYING, "pilot switched to OFFBOARD")
        elif stage == "shadow_wait" and inp.state is not None:
            o.start_flight = StartFlight(inp.state, None)
            self._stage = "shadow"
            self._move(o, Phase.SHADOW, "computing, logging and publishing; sending nothing")

    def _preflight(self, inp: ProcedureInput, o: _Out) -> None:
        """The pre-arm checks (exit 2 when one fails), then the proof of life."""
        f = self.cfg
        if self._stage == "preflight":
            refused = self._refusal(inp)
            if refused:
                self._end(o, 2, f"pre-arm: REFUSED: {refused}")
                return
            self._preflight_state = inp.state
            if f.require_obstacle_feed and inp.has_feed:
                self._stage, self._deadline = "feed_wait", inp.t_mono + f.obstacle_feed_wait_s
        if self._stage == "feed_wait" and inp.track_count == 0:
            if inp.t_mono > self._deadline:
                self._end(o, 2, f"pre-arm: REFUSED: no valid obstacle detection within "
                                f"{f.obstacle_feed_wait_s:g} s (flight.require_obstacle_feed)")
            return
        o.events.append(ev.PREFLIGHT_PASSED(inp.t_wall, mode=inp.vehicle_mode,
                                            tracks=inp.track_count if inp.has_feed else 0))
        self._move(o, Phase.STREAM_IDLE, "proof of life at idle thrust")
        self._stage, self._deadline = "idle", inp.t_mono + f.proof_of_life_s

    def _refusal(self, inp: ProcedureInput) -> str:
        """Why the vehicle may not be armed now ("" if it may)."""
        f = self.cfg
        if inp.state is None or inp.state_age_s > f.max_state_age_preflight_s:
            return f"no fresh local position and attitude (age {inp.state_age_s:.2f} s)"
        if inp.armed:
            return "the vehicle is already armed (use --no-arm to take over)"
        if inp.landed_state is not None and inp.landed_state != px4.LANDED_STATE_ON_GROUND:
            return "the vehicle is not on the ground (use --no-arm)"
        need = 1 | 8  # ESTIMATOR_ATTITUDE, ESTIMATOR_POS_HORIZ_REL
        if inp.estimator_flags is not None and (inp.estimator_flags & need) != need:
            return f"estimator not ready (flags {inp.estimator_flags:#x})"
        if inp.battery_percent is not None and 0 <= inp.battery_percent < f.min_battery_percent:
            return f"battery {inp.battery_percent} % < {f.min_battery_percent} %"
        return ""

    def _flying(self, inp: ProcedureInput, o: _Out) -> None:
        if inp.no_progress:
            self._move(o, Phase.EXITING, f"{inp.hold_reason or 'no progress along the mission'}: asking for Hold")
            self._hold_reason = inp.hold_reason
            self._ask(o, Command("mode", HOLD), self._after_no_progress_hold)
        elif inp.goal:
            self.goal_wall = inp.t_wall
            o.events.append(ev.GOAL(inp.t_wall, flight_time_s=self.flight_time_s))
            self._move(o, Phase.HOLDING, "goal reached")
            self._stage, self._deadline = "holding", inp.t_mono + self.cfg.hold_at_goal_s

    def _on_stop(self, inp: ProcedureInput, o: _Out) -> None:
        """SIGINT/SIGTERM: Hold (AUTO.LOITER) if armed in OFFBOARD, confirmed, then exit 0 (3 if
        Hold was not confirmed); else nothing more to send, exit 0."""
        if self._stage == "feed_wait":
            self._end(o, 0, "stopped before arming")
        elif not self.phase.commanding:
            self._end(o, 0, "")
        elif inp.armed and inp.vehicle_mode == "OFFBOARD":
            self._move(o, Phase.EXITING, "stop requested: switching to Hold")  # streaming on meanwhile
            self._ask(o, Command("mode", HOLD), self._after_stop_hold)
        else:
            self._move(o, Phase.PASSIVE, "stopped")
            self._end(o, 0, "")

    # --- a command and its confirmation ------------------------------------------------------
    def _step_exchange(self, inp: ProcedureInput, o: _Out) -> None:
        ex = self._exchange
        assert ex is not None
        if ex.deadline is None:
            if inp.reply is None:  # not carried out yet
                return
            ex.ack, ex.deadline = result_name(inp.reply.result), inp.t_mono + self.cfg.mode_confirm_s
        c = ex.command
        if (inp.armed if c.kind == "arm" else inp.vehicle_mode == c.mode):
            o.events.append(ev.ARMED(inp.t_wall, ack=ex.ack) if c.kind == "arm"
                            else ev.MODE_CONFIRMED(inp.t_wall, mode=c.mode, ack=ex.ack))
            self._exchange = None
            ex.then(True, inp, o)
            return
        if inp.t_mono < ex.deadline:
            return
        o.events.append(ev.ARMING_NOT_CONFIRMED(inp.t_wall, attempt=ex.attempt, ack=ex.ack) if c.kind == "arm"
                        else ev.MODE_NOT_ENTERED(inp.t_wall, mode=c.mode, attempt=ex.attempt, ack=ex.ack))
        if ex.attempt < self.cfg.mode_retries:
            ex.attempt, ex.deadline = ex.attempt + 1, None
            o.command = c
        else:
            self._exchange = None
            ex.then(False, inp, o)

    def _after_offboard(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        if not ok:
            self._move(o, Phase.PASSIVE)
            self._end(o, 3, "mode switch refused: OFFBOARD not entered (see the ACKs above)")
        elif inp.stop:
            self._stage = "idle"  # the stop is handled at the next step, from the stream
        else:
            self._ask(o, Command("arm"), self._after_arm)

    def _after_arm(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        if not ok:
            self._end(o, 3, "arming refused")
            return
        state = inp.state or self._preflight_state
        assert state is not None  # the pre-arm checks had one
        self._start(inp, o, state, ramp=True)
        self._move(o, Phase.FLYING, "SMPC in control, thrust ramping up")

    def _after_no_progress_hold(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        self._move(o, Phase.PASSIVE, "Hold confirmed" if ok else "Hold NOT confirmed")
        why = self._hold_reason
        if not why or why == "no progress along the mission":
            why = f"no progress along the mission for {self.cfg.no_progress_timeout_s:g} s"
        self._end(o, 4, f"{why}: holding{'' if ok else ' (Hold not confirmed)'}")

    def _after_land(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        if not ok:
            self._end(o, 3, "AUTO.LAND not confirmed")
            return
        self._move(o, Phase.LANDING, "AUTO.LAND confirmed: nothing sent")
        self._stage, self._deadline = "landing", inp.t_mono + self.cfg.disarm_timeout_s

    def _after_hold_at_goal(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        self._move(o, Phase.PASSIVE)
        self._end(o, 0, "mission complete")

    def _after_stop_hold(self, ok: bool, inp: ProcedureInput, o: _Out) -> None:
        self._move(o, Phase.PASSIVE, "Hold confirmed" if ok else "Hold NOT confirmed")
        self._end(o, 0 if ok else 3, "")
