"""The flight procedure, stepped with made-up inputs and times (no link, no clock, no thread):
every path from the pre-arm checks to the exit code, against a scripted vehicle that answers
commands as PX4 does (an ACK now, the mode in a later HEARTBEAT) or refuses them."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from smpc_offboard.app.config import FlightConfig
from smpc_offboard.app.policy import TickOutput
from smpc_offboard.app.procedure import (
    Command,
    Ending,
    Phase,
    Procedure,
    ProcedureInput,
    ProcedureOutput,
    Reply,
    mavlink_command,
    phase_event,
)
from smpc_offboard.app.runner import TickFlags
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.types import VehicleState
from smpc_offboard.core import frames
from smpc_offboard.io.mavlink import px4

DT = 0.05  # the daemon's 20 Hz


def _state(t: float) -> VehicleState:
    return VehicleState(t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), frames.level_q_enu_flu(0.0))


@dataclass
class Vehicle:
    """PX4 as the procedure sees it: a command is ACKed at once and shows in the HEARTBEAT
    `lag_s` later; refused modes and arming are DENIED / TEMPORARILY_REJECTED; `ack` None: the
    ACK is lost (the command still acts)."""

    mode: str = "POSCTL"
    armed: bool = False
    landed_state: int | None = px4.LANDED_STATE_ON_GROUND
    lag_s: float = 0.3
    refuse_modes: set[str] = field(default_factory=set)
    ignore_modes: set[str] = field(default_factory=set)   # ACKed, never entered
    refuse_arm: bool = False
    ack: int | None = 0
    disarm_after_land_s: float | None = 8.0
    pending: list[tuple[float, str, object]] = field(default_factory=list)
    commands: list[tuple[float, Command]] = field(default_factory=list)

    def command(self, t: float, c: Command) -> int | None:
        self.commands.append((t, c))
        if c.kind == "arm":
            if self.refuse_arm:
                return 1
            self.pending.append((t + self.lag_s, "armed", True))
            return self.ack
        if c.mode in self.refuse_modes:
            return 2
        if c.mode not in self.ignore_modes:
            self.pending.append((t + self.lag_s, "mode", c.mode))
            if c.mode == "AUTO.LAND" and self.disarm_after_land_s is not None:
                self.pending.append((t + self.lag_s + self.disarm_after_land_s, "armed", False))
        return self.ack

    def advance(self, t: float) -> None:
        for item in [p for p in self.pending if p[0] <= t]:
            self.pending.remove(item)
            setattr(self, item[1], item[2])


@dataclass
class Run:
    """What a driven procedure said, in order."""

    outputs: list[tuple[float, ProcedureOutput]]
    proc: Procedure
    vehicle: Vehicle

    @property
    def ending(self) -> Ending | None:
        return self.proc.ending

    def events(self, kind: str | None = None) -> list[Event]:
        return [e for _, o in self.outputs for e in o.events if kind is None or e.kind == kind]

    def moves(self) -> list[tuple[str, str]]:
        return [(p.value, why) for _, o in self.outputs for p, why in o.moves]

    def asked(self) -> list[Command]:
        return [c for _, c in self.vehicle.commands]

    def first(self, pred: object) -> tuple[float, ProcedureOutput]:
        return next((t, o) for t, o in self.outputs if pred(o))  # type: ignore[operator]


def drive(proc: Procedure, veh: Vehicle | None = None, *, until_s: float = 60.0, fresh_from: float = 0.0,
          age_s: float = 0.02, tracks: int = 1, has_feed: bool = True, goal_at: float | None = None,
          no_progress_at: float | None = None, left_at: float | None = None, stop_at: float | None = None,
          est: int | None = None, battery: int | None = None) -> Run:
    """Step at 20 Hz until the procedure ends (or until_s), carrying out its commands on the
    vehicle and stepping again at once with the reply, as runner.py does."""
    veh = veh or Vehicle()
    outs: list[tuple[float, ProcedureOutput]] = []
    started = None
    t = 0.0
    while t <= until_s and proc.ending is None:
        veh.advance(t)
        reply: Reply | None = None
        while True:
            flying = started is not None
            inp = ProcedureInput(
                t_mono=t, t_wall=1000.0 + t, state=_state(1000.0 + t) if t >= fresh_from else None,
                state_age_s=age_s if t >= fresh_from else float("inf"), vehicle_mode=veh.mode, armed=veh.armed,
                landed_state=veh.landed_state, estimator_flags=est, battery_percent=battery, has_feed=has_feed,
                track_count=tracks, reply=reply, goal=flying and goal_at is not None and t >= goal_at,
                no_progress=flying and no_progress_at is not None and t >= no_progress_at,
                left_offboard="the vehicle left OFFBOARD (now POSCTL): stopped commanding"
                if flying and left_at is not None and t >= left_at else None,
                stop=stop_at is not None and t >= stop_at)
            out = proc.step(inp)
            outs.append((t, out))
            if out.start_flight is not None:
                started = t
            if out.command is None or out.ending is not None:
                break
            reply = Reply(veh.command(t, out.command))
        t = round(t + DT, 6)
    return Run(outs, proc, veh)


def test_happy_flight_idle_offboard_arm_fly_hold_land() -> None:
    f = FlightConfig()
    run = drive(Procedure(f), goal_at=20.0)
    assert run.ending == Ending(0, "mission complete")
    assert [e.kind for e in run.events()] == ["preflight_passed", "mode_confirmed", "armed", "goal", "mode_confirmed",
                                              "landed"]
    assert run.moves() == [("stream_idle", "proof of life at idle thrust"),
                           ("flying", "SMPC in control, thrust ramping up"), ("holding", "goal reached"),
                           ("exiting", "asking for AUTO.LAND"), ("landing", "AUTO.LAND confirmed: nothing sent")]
    assert run.asked() == [Command("mode", "OFFBOARD"), Command("arm"), Command("mode", "AUTO.LAND")]
    t_offboard = run.vehicle.commands[0][0]
    assert f.proof_of_life_s <= t_offboard < f.proof_of_life_s + DT + 1e-9  # after the idle stream, at once
    # confirmed by the HEARTBEAT (0.3 s after the ACK), not by the ACK
    t_conf, _ = run.first(lambda o: any(e.kind == "mode_confirmed" for e in o.events))
    assert t_conf == pytest.approx(t_offboard + 0.3, abs=DT + 1e-9)
    assert run.events("mode_confirmed")[0]["ack"] == "ACCEPTED"
    t_start, o = run.first(lambda o: o.start_flight is not None)
    assert o.start_flight is not None and o.start_flight.ramp_start_mono == t_start  # the ramp from arming
    goal = run.events("goal")[0]
    assert goal["flight_time_s"] == pytest.approx(20.0 - t_start, abs=1e-9)
    assert run.proc.flight_time_s == pytest.approx(20.0 - t_start, abs=1e-9)
    t_land = run.vehicle.commands[2][0]
    assert t_land == pytest.approx(20.0 + f.hold_at_goal_s, abs=DT + 1e-9)
    assert run.proc.phase is Phase.LANDING and not run.vehicle.armed


def test_without_landing_the_hold_at_the_goal_ends_in_hold() -> None:
    run = drive(Procedure(FlightConfig(land=False)), goal_at=10.0)
    assert run.ending == Ending(0, "mission complete")
    assert run.asked()[-1] == Command("mode", "AUTO.LOITER")
    assert run.moves()[-2:] == [("exiting", "asking for Hold"), ("passive", "")]


def test_refused_offboard_three_tries_then_exit_3_and_no_arming() -> None:
    f = FlightConfig()
    run = drive(Procedure(f), Vehicle(refuse_modes={"OFFBOARD"}))
    assert run.ending == Ending(3, "mode switch refused: OFFBOARD not entered (see the ACKs above)")
    tries = run.events("mode_not_entered")
    assert [(e["mode"], e["attempt"], e["ack"]) for e in tries] == [("OFFBOARD", i, "DENIED") for i in (1, 2, 3)]
    assert run.asked() == [Command("mode", "OFFBOARD")] * 3
    times = [t for t, _ in run.vehicle.commands]
    assert np.diff(times) == pytest.approx([f.mode_confirm_s] * 2, abs=DT + 1e-9)  # each waits for the HEARTBEAT
    assert run.moves()[-1] == ("passive", "")


def test_an_acked_switch_that_the_heartbeat_never_shows_is_not_entered() -> None:
    run = drive(Procedure(FlightConfig()), Vehicle(ignore_modes={"OFFBOARD"}))
    assert run.ending is not None and run.ending.code == 3
    assert [e["ack"] for e in run.events("mode_not_entered")] == ["ACCEPTED"] * 3


def test_a_lost_ack_still_confirms_by_the_heartbeat() -> None:
    run = drive(Procedure(FlightConfig(land=False)), Vehicle(ack=None), goal_at=10.0)
    assert run.ending == Ending(0, "mission complete")
    assert run.events("mode_confirmed")[0]["ack"] == "no ACK" and run.events("armed")[0]["ack"] == "no ACK"


def test_refused_arming_three_tries_then_exit_3() -> None:
    run = drive(Procedure(FlightConfig()), Vehicle(refuse_arm=True))
    assert run.ending == Ending(3, "arming refused")
    tries = run.events("arming_not_confirmed")
    assert [(e["attempt"], e["ack"]) for e in tries] == [(i, "TEMPORARILY_REJECTED") for i in (1, 2, 3)]
    assert run.moves()[-1] == ("passive", "shutting down")
    assert not any(o.start_flight for _, o in run.outputs)


def test_leaving_offboard_in_flight_ends_with_3_and_the_policys_reason() -> None:
    run = drive(Procedure(FlightConfig()), left_at=8.0)
    assert run.ending == Ending(3, "the vehicle left OFFBOARD (now POSCTL): stopped commanding")
    assert run.moves()[-1][0] == "passive" and run.asked() == [Command("mode", "OFFBOARD"), Command("arm")]
    t_end = run.outputs[-1][0]
    assert t_end == pytest.approx(8.0, abs=1e-9)


def test_leaving_offboard_in_the_hold_at_the_goal_ends_with_3() -> None:
    run = drive(Procedure(FlightConfig()), goal_at=8.0, left_at=9.0)
    assert run.ending is not None and run.ending.code == 3 and Command("mode", "AUTO.LAND") not in run.asked()


@pytest.mark.parametrize(("hold_ok", "reason"), [
    (True, "no progress along the mission for 30 s: holding"),
    (False, "no progress along the mission for 30 s: holding (Hold not confirmed)")])
def test_no_progress_asks_for_hold_and_exits_4(hold_ok: bool, reason: str) -> None:
    veh = Vehicle(refuse_modes=set() if hold_ok else {"AUTO.LOITER"})
    run = drive(Procedure(FlightConfig()), veh, no_progress_at=40.0)
    assert run.ending == Ending(4, reason)
    assert run.asked()[2:] == [Command("mode", "AUTO.LOITER")] * (1 if hold_ok else 3)
    assert run.moves()[-2:] == [("exiting", "no progress along the mission: asking for Hold"),
                                ("passive", "Hold confirmed" if hold_ok else "Hold NOT confirmed")]
    assert run.vehicle.commands[2][0] == pytest.approx(40.0)


@pytest.mark.parametrize(("hold_ok", "code"), [(True, 0), (False, 3)])
def test_a_stop_in_flight_asks_for_hold(hold_ok: bool, code: int) -> None:
    veh = Vehicle(refuse_modes=set() if hold_ok else {"AUTO.LOITER"})
    run = drive(Procedure(FlightConfig()), veh, stop_at=10.0)
    assert run.ending == Ending(code, "")
    assert run.moves()[-2:] == [("exiting", "stop requested: switching to Hold"),
                                ("passive", "Hold confirmed" if hold_ok else "Hold NOT confirmed")]
    assert run.vehicle.commands[2] == (10.0, Command("mode", "AUTO.LOITER"))


def test_a_stop_before_arming_sends_nothing_more() -> None:
    run = drive(Procedure(FlightConfig()), stop_at=0.5)
    assert run.ending == Ending(0, "") and run.asked() == []
    assert run.moves() == [("stream_idle", "proof of life at idle thrust"), ("passive", "stopped")]


def test_a_stop_while_offboard_is_confirmed_is_seen_after_the_switch_never_arms() -> None:
    run = drive(Procedure(FlightConfig()), stop_at=1.6)
    assert run.ending == Ending(0, "") and run.asked() == [Command("mode", "OFFBOARD")]
    assert run.moves()[-1] == ("passive", "stopped")


def test_a_stop_while_waiting_for_the_first_detection() -> None:
    run = drive(Procedure(FlightConfig()), tracks=0, stop_at=3.0)
    assert run.ending == Ending(0, "stopped before arming") and run.moves() == []


def test_a_stop_while_landing_sends_nothing() -> None:
    run = drive(Procedure(FlightConfig()), Vehicle(disarm_after_land_s=None), goal_at=8.0, stop_at=15.0)
    assert run.ending == Ending(0, "") and run.proc.phase is Phase.LANDING


def test_landing_without_a_disarm_in_time_is_exit_3() -> None:
    f = FlightConfig(disarm_timeout_s=5.0)
    run = drive(Procedure(f), Vehicle(disarm_after_land_s=None), goal_at=8.0)
    assert run.ending == Ending(3, "not disarmed after landing")
    assert run.outputs[-1][0] == pytest.approx(8.0 + f.hold_at_goal_s + 0.3 + 5.0, abs=2 * DT)


def test_a_refused_auto_land_is_exit_3() -> None:
    run = drive(Procedure(FlightConfig()), Vehicle(refuse_modes={"AUTO.LAND"}), goal_at=8.0)
    assert run.ending == Ending(3, "AUTO.LAND not confirmed")
    assert run.moves()[-1] == ("passive", "shutting down")


@pytest.mark.parametrize(("kwargs", "veh", "said"), [
    ({"age_s": 0.8}, Vehicle(), "no fresh local position and attitude (age 0.80 s)"),
    ({"fresh_from": 1.0}, Vehicle(), "no fresh local position and attitude (age inf s)"),
    ({}, Vehicle(armed=True), "the vehicle is already armed (use --no-arm to take over)"),
    ({}, Vehicle(landed_state=px4.LANDED_STATE_IN_AIR), "the vehicle is not on the ground (use --no-arm)"),
    ({"est": 1}, Vehicle(), "estimator not ready (flags 0x1)"),
    ({"battery": 12}, Vehicle(), "battery 12 % < 20 %"),
])
def test_preflight_refusals_exit_2_at_once(kwargs: dict[str, object], veh: Vehicle, said: str) -> None:
    run = drive(Procedure(FlightConfig()), veh, **kwargs)  # type: ignore[arg-type]
    assert run.ending == Ending(2, f"pre-arm: REFUSED: {said}")
    assert len(run.outputs) == 1 and run.asked() == [] and run.moves() == []


def test_preflight_passes_with_a_ready_estimator_and_an_unknown_battery() -> None:
    run = drive(Procedure(FlightConfig()), est=1 | 8 | 16, battery=-1, until_s=0.5)
    assert run.ending is None and [e.kind for e in run.events()] == ["preflight_passed"]
    assert run.events()[0]["tracks"] == 1


def test_no_obstacle_detection_within_the_wait_is_refused() -> None:
    f = FlightConfig(obstacle_feed_wait_s=4.0)
    run = drive(Procedure(f), tracks=0)
    assert run.ending == Ending(2, "pre-arm: REFUSED: no valid obstacle detection within 4 s "
                                   "(flight.require_obstacle_feed)")
    assert run.outputs[-1][0] == pytest.approx(4.0 + DT, abs=1e-9) and run.asked() == []


def test_without_a_feed_nothing_is_awaited() -> None:
    run = drive(Procedure(FlightConfig()), tracks=0, has_feed=False, until_s=0.1)
    assert run.events("preflight_passed")[0]["tracks"] == 0 and run.proc.phase is Phase.STREAM_IDLE


def test_no_arm_streams_until_the_pilot_arms_and_switches_then_flies_without_a_ramp() -> None:
    veh = Vehicle()
    proc = Procedure(FlightConfig(), "no_arm")
    waiting = drive(proc, veh, until_s=5.0)
    assert waiting.ending is None and waiting.asked() == []
    assert waiting.moves() == [("wait_pilot", "streaming; waiting for a pilot to arm and switch to OFFBOARD")]
    veh.mode, veh.armed = "OFFBOARD", True
    run = drive(proc, veh, until_s=1.0, goal_at=0.0)
    _, o = run.first(lambda o: o.start_flight is not None)
    assert o.start_flight is not None and o.start_flight.ramp_start_mono is None
    assert run.moves()[0] == ("flying", "pilot switched to OFFBOARD")
    assert run.asked() == [] and run.proc.phase is Phase.HOLDING


def test_no_arm_stopped_while_waiting() -> None:
    run = drive(Procedure(FlightConfig(), "no_arm"), stop_at=2.0)
    assert run.ending == Ending(0, "") and run.moves()[-1] == ("passive", "stopped") and run.asked() == []


def test_shadow_computes_from_the_first_state_and_never_commands() -> None:
    run = drive(Procedure(FlightConfig(), "shadow"), fresh_from=1.0, stop_at=5.0, goal_at=2.0)
    t, o = run.first(lambda o: o.start_flight is not None)
    assert t == pytest.approx(1.0) and o.start_flight is not None and o.start_flight.ramp_start_mono is None
    assert run.moves() == [("shadow", "computing, logging and publishing; sending nothing")]
    assert run.ending == Ending(0, "") and run.outputs[-1][0] == pytest.approx(5.0) and run.asked() == []
    assert run.events() == []  # no goal, no hold: shadow flies nothing


def test_the_procedure_says_nothing_once_over() -> None:
    proc = Procedure(FlightConfig())
    run = drive(proc, Vehicle(armed=True))
    assert run.ending is not None
    again = proc.step(ProcedureInput(99.0, 1099.0, _state(1099.0), 0.0, "POSCTL", False, stop=True))
    assert again == ProcedureOutput()


def test_commands_in_mavlinks_numbers() -> None:
    assert mavlink_command(Command("mode", "OFFBOARD")) == (176, (1.0, 6.0, 0.0))
    assert mavlink_command(Command("mode", "AUTO.LOITER")) == (176, (1.0, 4.0, 3.0))
    assert mavlink_command(Command("mode", "AUTO.LAND")) == (176, (1.0, 4.0, 6.0))
    assert mavlink_command(Command("arm")) == (400, (1.0,))
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        mavlink_command(Command("mode", "OFFBORD"))


def test_phase_events_only_for_changes() -> None:
    assert phase_event(1.0, Phase.FLYING, Phase.FLYING) is None
    e = phase_event(1.0, Phase.FLYING, Phase.HOLDING, "goal reached")
    assert e is not None and (e["old"], e["new"], e["why"]) == ("flying", "holding", "goal reached")
    assert e.text == "phase flying -> holding: goal reached"


def test_tick_flags_latch_until_the_next_flight_and_wake_once() -> None:
    flags = TickFlags()
    flags.on_tick(TickOutput(None, None))
    assert flags.read() == (False, False, None, "") and not flags.wake.is_set()
    flags.on_tick(TickOutput(None, None, goal_reached=True))
    assert flags.wake.is_set()
    flags.wake.clear()
    flags.on_tick(TickOutput(None, None))  # the goal stays said
    flags.on_tick(TickOutput(None, None, phase=Phase.PASSIVE, reason="left"))
    assert flags.read() == (True, False, "left", "") and flags.wake.is_set()
    flags.new_flight()
    assert flags.read() == (False, False, None, "")


def test_a_changed_config_changes_the_procedure() -> None:
    """The procedure reads its times from FlightConfig (the simulator's and the daemon's)."""
    f = replace(FlightConfig(), proof_of_life_s=3.0, mode_confirm_s=0.5, mode_retries=1)
    run = drive(Procedure(f), Vehicle(ignore_modes={"OFFBOARD"}))
    assert run.vehicle.commands[0][0] == pytest.approx(3.0, abs=DT)
    assert len(run.events("mode_not_entered")) == 1
    assert run.outputs[-1][0] == pytest.approx(3.5, abs=2 * DT)
