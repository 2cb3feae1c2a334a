"""The daemon's per-tick policy, driven tick by tick with made-up inputs and times (no link,
no feed, no clock, no sleep), and the control loop around it with a fake vehicle and a
manual clock."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.app.config import FlightConfig, LoopConfig, controller_for_scenario
from smpc_offboard.app.loop import ControlLoop
from smpc_offboard.app.policy import ActiveFlight, Phase, TickInput, TickOutput, TickPolicy
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.scenario import MissionSpec, load_scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.io.mavlink import px4
from tests.fakes import FakeClock

ROOT = Path(__file__).resolve().parents[1]
SHORT = load_scenario(ROOT / "scenarios/short.toml")
HOVER, HOVER_N = 0.5, 1.5 * 9.81
YAW = 0.6


def _state(t: float, pos: tuple[float, float, float] = (0.0, 0.0, 5.0), yaw: float = YAW) -> VehicleState:
    return VehicleState(t, pos, (0.0, 0.0, 0.0), frames.level_q_enu_flu(yaw), armed=True, mode="OFFBOARD",
                        landed=False)


def _policy(ramp_start: float | None = None, spec: MissionSpec = SHORT.mission, **flight: float) -> TickPolicy:
    p = TickPolicy(LoopConfig(), FlightConfig(**flight), HOVER, HOVER_N)  # type: ignore[arg-type]
    mission = Mission(spec, np.array([0.0, 0.0, 5.0]))
    p.start_flight(ActiveFlight(mission, SmpcController(controller_for_scenario(SHORT), mission), ramp_start))
    return p


def _inp(t: float, phase: Phase, *, age: float = 0.01, mode: str = "OFFBOARD", state: VehicleState | None = None,
         feed_age: float | None = None, stopping: bool = False, landed: int | None = None) -> TickInput:
    return TickInput(t_mono=t, t_wall=1000.0 + t, phase=phase, state=state or _state(1000.0 + t), state_age_s=age,
                     vehicle_mode=mode, landed_state=landed, feed_age_s=feed_age, stopping=stopping)


def _kinds(out: TickOutput) -> list[str]:
    """Its events but the periodic status."""
    return [e.kind for e in out.events if e.kind != "status"]


def test_proof_of_life_is_level_at_idle_thrust_and_the_vehicles_yaw() -> None:
    out = _policy().tick(_inp(0.0, Phase.STREAM_IDLE))
    assert out.setpoint is not None and out.result is None
    assert out.setpoint.thrust_normalized == pytest.approx(FlightConfig().idle_thrust)
    phi, theta, psi = frames.euler_zxy_from_quat(out.setpoint.q_enu_flu)
    assert (phi, theta) == pytest.approx((0.0, 0.0), abs=1e-12) and psi == pytest.approx(YAW, abs=1e-12)


@pytest.mark.parametrize("phase", [Phase.CONNECTING, Phase.LANDING, Phase.PASSIVE])
def test_phases_that_send_nothing(phase: Phase) -> None:
    out = _policy().tick(_inp(0.0, phase))
    assert out.setpoint is None and out.result is None and out.events == ()  # nothing to say either


def test_shadow_computes_and_never_sends() -> None:
    out = _policy().tick(_inp(0.0, Phase.SHADOW))
    assert out.result is not None and out.setpoint is None


def test_wait_pilot_hovers_only_in_the_air() -> None:
    p = _policy()
    on_ground = p.tick(_inp(0.0, Phase.WAIT_PILOT, landed=px4.LANDED_STATE_ON_GROUND))
    in_air = p.tick(_inp(0.02, Phase.WAIT_PILOT, landed=px4.LANDED_STATE_IN_AIR))
    assert on_ground.setpoint is not None and on_ground.setpoint.thrust_normalized == FlightConfig().idle_thrust
    assert in_air.setpoint is not None and in_air.setpoint.thrust_normalized == HOVER


def test_the_thrust_ramps_from_idle_after_arming() -> None:
    """Half-way through ramp_s the thrust is half-way from idle to the SMPC's."""
    p = _policy(ramp_start=10.0, ramp_s=1.0)
    out = p.tick(_inp(10.5, Phase.FLYING))
    assert out.setpoint is not None and out.result is not None
    idle, smpc = FlightConfig().idle_thrust, out.result.setpoint.thrust_normalized
    assert out.setpoint.thrust_normalized == pytest.approx(idle + 0.5 * (smpc - idle), abs=1e-12)
    later = p.tick(_inp(11.5, Phase.FLYING))
    assert later.setpoint is not None and later.result is not None
    assert later.setpoint.thrust_normalized == later.result.setpoint.thrust_normalized  # ramp done


def test_leaving_offboard_stops_commanding() -> None:
    p = _policy()
    out = p.tick(_inp(0.0, Phase.FLYING, mode="POSCTL"))
    assert out.setpoint is None and out.phase is Phase.PASSIVE and "POSCTL" in out.reason
    assert _kinds(out) == ["left_offboard"]
    # while a stop is handled (Hold asked for), the mode change is the procedure's
    handing_over = p.tick(_inp(0.02, Phase.FLYING, mode="AUTO.LOITER", stopping=True))
    assert handing_over.phase is None and handing_over.setpoint is not None


def test_stale_telemetry_level_hover_then_nothing_then_resume() -> None:
    loop = LoopConfig()
    p = _policy()
    t, seen = 0.0, []
    outs = []
    while t < loop.stale_hover_s + 0.3:  # telemetry stale from t = 0
        outs.append(p.tick(_inp(t, Phase.FLYING, age=loop.stale_state_s + 0.1 + t)))
        t += 0.02
    hovering = [o for o in outs if o.setpoint is not None]
    silent = [o for o in outs if o.setpoint is None]
    assert all(o.setpoint.thrust_normalized == HOVER for o in hovering)  # type: ignore[union-attr]
    assert len(hovering) == math.ceil(loop.stale_hover_s / 0.02 - 1e-9) and len(silent) > 5
    seen = [k for o in outs for k in _kinds(o)]
    assert seen == ["telemetry_stale", "stopped_commanding"]  # each said once
    assert sum(o.stale_started for o in outs) == 1
    back = p.tick(_inp(t, Phase.FLYING))
    assert back.setpoint is not None and back.result is not None and _kinds(back) == ["telemetry_fresh"]


def test_a_silent_feed_slows_the_mission_to_a_stop() -> None:
    f = FlightConfig()
    p = _policy()
    assert p.speed_scale(0.0, f.feed_timeout_s) == (1.0, [])
    half, evs = p.speed_scale(1.0, f.feed_timeout_s + 0.5 * f.feed_stop_s)
    assert half == pytest.approx(0.5) and [e.kind for e in evs] == ["feed_silent"]
    zero, evs = p.speed_scale(2.0, f.feed_timeout_s + 2 * f.feed_stop_s)
    assert zero == 0.0 and evs == []  # said once
    one, evs = p.speed_scale(3.0, 0.1)
    assert one == 1.0 and [e.kind for e in evs] == ["feed_back"]


def test_goal_reached_when_the_mission_is_done_and_the_vehicle_at_the_goal() -> None:
    """A 5 m hop at 10 m/s (0.5 s): the mission's time runs out while the vehicle is still at
    the start (not reached), then the vehicle is at the goal (reached), only while flying."""
    hop = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 5.0), (5.0, 0.0, 5.0)), speed_m_s=10.0)
    p = _policy(spec=hop)
    assert p.flight is not None
    at_start = [p.tick(_inp(0.02 * i, Phase.FLYING)).goal_reached for i in range(50)]  # 1 s
    assert not any(at_start)
    goal = tuple(p.flight.mission.goal_enu_m)
    assert p.tick(_inp(1.0, Phase.FLYING, state=_state(1001.0, goal))).goal_reached  # type: ignore[arg-type]
    holding = p.tick(_inp(1.02, Phase.HOLDING, state=_state(1001.02, goal)))  # type: ignore[arg-type]
    assert not holding.goal_reached and holding.setpoint is not None


def test_status_every_two_seconds_names_the_nearest_clearance() -> None:
    p = _policy()
    obs = ObstaclePrediction("o1", 1.0, np.tile([4.0, 3.0], (30, 1)), np.tile(0.1 * np.eye(2), (30, 1, 1)))
    kinds = []
    for i in range(150):  # 3 s at 50 Hz
        inp = _inp(0.02 * i, Phase.FLYING)
        out = p.tick(TickInput(**{**inp.__dict__, "predictions": (obs,)}))
        kinds += [e for e in out.events if e.kind == "status"]
    assert len(kinds) == 2
    assert kinds[0]["clearance_m"] == pytest.approx(5.0 - 1.0)


# --- the loop around it ------------------------------------------------------------------------
class FakeVehicle:
    """The link as the loop sees it: a state, a mode, and what was sent."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.sent: list[tuple[np.ndarray, float]] = []
        self.mode_name = "OFFBOARD"
        self.fresh = True

    def state(self) -> tuple[VehicleState | None, float]:
        return _state(self.clock.wall()), 0.01 if self.fresh else 5.0

    def mode(self) -> tuple[str, bool, float]:
        return self.mode_name, True, 0.1

    def landed_state(self) -> int | None:
        return px4.LANDED_STATE_IN_AIR

    def position_received_mono(self) -> float:
        return self.clock.t - 0.004

    def send_attitude_target(self, q_ned_frd: np.ndarray, thrust: float, rates_frd: np.ndarray | None = None) -> None:
        self.sent.append((np.asarray(q_ned_frd), thrust))


def test_the_loop_sends_what_the_policy_says_in_mavlinks_frames() -> None:
    clock = FakeClock()
    veh = FakeVehicle(clock)
    phase = [Phase.FLYING]
    events: list[Event] = []
    outs: list[TickOutput] = []
    records: list[dict[str, object]] = []
    loop = ControlLoop(_policy(), veh, LoopConfig(), phase=lambda: phase[0], stopping=lambda: False,
                       on_output=outs.append, emit=events.append, clock=clock, record=records.append)
    for _ in range(10):
        loop.tick_once()
        clock.t += 0.02
    assert len(veh.sent) == 10 and loop.stats.sent == 10 and len(loop.stats.step_ms) == 10
    q_ned, thrust = veh.sent[-1]
    last = outs[-1].setpoint
    assert last is not None and thrust == last.thrust_normalized
    np.testing.assert_allclose(frames.q_ned_frd_to_enu_flu(q_ned), last.q_enu_flu, atol=1e-12)
    assert loop.stats.latency_ms.last == pytest.approx(4.0)
    assert len(records) == 10 and records[-1]["phase"] == "flying" and "diag" in records[-1]
    veh.mode_name = "POSCTL"
    loop.tick_once()
    assert outs[-1].phase is Phase.PASSIVE and len(veh.sent) == 10
    assert [e.kind for e in events if e.kind != "status"] == ["left_offboard"]


def test_the_loop_in_shadow_sends_nothing() -> None:
    clock = FakeClock()
    veh = FakeVehicle(clock)
    loop = ControlLoop(_policy(), veh, LoopConfig(), phase=lambda: Phase.SHADOW, stopping=lambda: False,
                       on_output=lambda o: None, emit=lambda e: None, clock=clock, shadow=True)
    for _ in range(5):
        loop.tick_once()
        clock.t += 0.02
    assert veh.sent == [] and len(loop.stats.step_ms) == 5


def test_no_progress_for_the_timeout_is_said_once_and_asks_for_an_end() -> None:
    """An obstacle parked on the goal: the vehicle holds short of it for ever. After
    no_progress_timeout_s without progress the policy says so once, and the procedure ends
    the flight in a Hold (exit 4)."""
    p = _policy(no_progress_timeout_s=2.0)
    blocker = ObstaclePrediction("g", 2.0, np.tile([1.0, 0.0], (30, 1)), np.tile(0.05 * np.eye(2), (30, 1, 1)))
    outs = []
    for i in range(250):  # 5 s, the vehicle held at the start
        inp = _inp(0.02 * i, Phase.FLYING)
        outs.append(p.tick(TickInput(**{**inp.__dict__, "predictions": (blocker,)})))
    flagged = [i for i, o in enumerate(outs) if o.no_progress]
    assert len(flagged) == 1 and 2.0 <= 0.02 * flagged[0] <= 3.6
    assert [k for o in outs for k in _kinds(o)].count("no_progress") == 1


def test_repeated_solver_failures_are_said_the_first_time_and_every_fiftieth() -> None:
    p = _policy()
    evs = [e.kind for ok in [False] * 120 + [True] for e in p.solver_events(0.0, ok, "primal infeasible", "brake")]
    assert evs == ["solver_failing", "solver_failing", "solver_failing", "solver_back"]


def test_timings_percentiles_in_constant_memory_known_answers() -> None:
    """The loop's Timings against numpy's percentiles of the same samples (within its 0.25 %
    bins), with memory that does not grow with the samples."""
    from smpc_offboard.app.loop import Timings

    rng = np.random.default_rng(4)
    x = np.exp(rng.normal(0.5, 0.6, 100_000))          # ms, log-normal like tick times
    t = Timings()
    size = t.counts.nbytes
    for v in x:
        t.append(float(v))
    assert len(t) == 100_000 and t.last == x[-1] and t.counts.nbytes == size
    for q in (50, 99, 99.9):
        assert t.percentile(q) == pytest.approx(float(np.percentile(x, q)), rel=3e-3)
    t.append(float("nan"))   # ignored, not counted
    assert len(t) == 100_000 and math.isnan(Timings().percentile(50))


def test_a_spent_flight_budget_is_said_once() -> None:
    """risk = flight with a budget of 1e-4 expected collision steps, an obstacle 0.5 m from the
    vehicle held beside it (sigma 0.22 m: about 1 % per MPC step): the ledger passes the budget
    within a second, and the policy says so once, with the figures."""

    p = TickPolicy(LoopConfig(), FlightConfig(), HOVER, HOVER_N)
    mission = Mission(SHORT.mission, np.array([0.0, 0.0, 5.0]))
    cfg = controller_for_scenario(SHORT, {"risk.mode": "flight", "risk.per_flight": 1e-4})
    p.start_flight(ActiveFlight(mission, SmpcController(cfg, mission), None))
    near = ObstaclePrediction("n", 2.0, np.tile([0.0, 2.5], (30, 1)), np.tile(0.05 * np.eye(2), (30, 1, 1)))
    said: list[tuple[int, Event]] = []
    for i in range(100):   # 2 s
        inp = _inp(0.02 * i, Phase.FLYING)
        out = p.tick(TickInput(**{**inp.__dict__, "predictions": (near,)}))
        said += [(i, e) for e in out.events if e.kind == "risk_budget_spent"]
    assert len(said) == 1
    i, e = said[0]
    assert 0.02 * i < 1.0
    assert e.fields["budget"] == 1e-4 and e.fields["spent"] > 1e-4
