"""The in-process simulator flies the daemon's own procedure and tick policy: the proof of
life, OFFBOARD and arming confirmed, the thrust ramp, the goal and its hold, the exit codes,
the no-progress hold and the feed-silence slowdown are the daemon's."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from smpc_offboard.app.config import FlightConfig
from smpc_offboard.contracts.scenario import Scenario, scenario_from_dict
from smpc_offboard.contracts.tomlconf import ConfigError, read_toml
from tools.procs import REPO_ROOT
from tools.sim import SimOptions, flight_config, fly

SHORT_DATA = read_toml(REPO_ROOT / "scenarios/short.toml")


def _short(**changes: object) -> Scenario:
    data = copy.deepcopy(SHORT_DATA)
    data.update(changes)
    return scenario_from_dict(data, "short (test)")


def test_the_short_scenario_flies_to_its_goal_through_the_procedure() -> None:
    f = flight_config(SimOptions())
    fl = fly(_short(), None, SimOptions(seed=1))
    s = fl.summary()
    assert (s["exit_code"], s["exit_reason"], s["phase_end"]) == (0, "mission complete", "passive")
    assert s["goal_reached"] and s["collisions"] == 0
    kinds = [e.kind for e in fl.daemon_events if e.kind not in ("status", "phase", "guide_detour")]
    assert kinds == ["preflight_passed", "mode_confirmed", "armed", "goal", "mode_confirmed"]
    modes = [e["mode"] for e in fl.daemon_events if e.kind == "mode_confirmed"]
    assert modes == ["OFFBOARD", "AUTO.LOITER"]  # the simulator's flight ends in Hold, not a landing
    phases = [e["new"] for e in fl.daemon_events if e.kind == "phase"]
    assert phases == ["stream_idle", "flying", "holding", "exiting", "passive"]
    # armed after the daemon's proof of life, and the goal time from arming
    armed = next(e for e in fl.events if e.kind == "mock.armed")
    assert f.proof_of_life_s <= armed.t < f.proof_of_life_s + 0.03
    goal = next(e for e in fl.daemon_events if e.kind == "goal")
    assert fl.goal_time_s is not None and 8.0 < fl.goal_time_s < 20.0
    # said by the procedure at its next step, the tick after the policy saw the goal
    assert goal["flight_time_s"] == pytest.approx(fl.goal_time_s + 0.02, abs=1e-6)
    assert fl.t[0] == pytest.approx(armed.t, abs=1e-9)  # the first controlled tick is the arming's
    # the policy's thrust ramp: from idle, half-way to the SMPC's after ramp_s / 2, done after ramp_s
    assert fl.sp_thrust[0] == pytest.approx(f.idle_thrust, abs=1e-12)
    half = int(round(0.5 * f.ramp_s * 50))
    assert f.idle_thrust < fl.sp_thrust[half] < fl.sp_thrust[int(f.ramp_s * 50) + 5]
    # the hold at the goal: the controlled ticks end hold_at_goal_s after the goal
    assert fl.t[-1] - armed.t == pytest.approx(fl.goal_time_s + f.hold_at_goal_s, abs=0.03)


def test_a_goal_covered_by_a_static_obstacle_ends_in_a_hold_with_exit_4() -> None:
    """A static cylinder on the goal: the guide says the goal is covered and the vehicle waits
    at the nearest free point; after flight.blocked_hold_s the procedure asks for Hold and ends
    with 4, the reason in the flight's summary, as the daemon does (issue 27: such flights ran
    to the simulator's time limit)."""
    blocked = _short(obstacles=[{"id": "g", "center_enu_m": [30.0, 0.0], "radius_m": 2.5, "motion": "static"}])
    opts = SimOptions(seed=2, seconds=60.0, flight=FlightConfig(land=False, blocked_hold_s=5.0,
                                                                no_progress_timeout_s=30.0))
    fl = fly(blocked, None, opts)
    s = fl.summary()
    assert s["exit_code"] == 4 and s["phase_end"] == "passive"
    assert s["exit_reason"] == "the goal is covered by g for 5 s: holding"
    assert not s["goal_reached"] and s["collisions"] == 0 and s["goal_time_s"] is None
    said = [e.kind for e in fl.daemon_events]
    assert said.count("guide_blocked") == 1 and "goal" not in said and "no_progress" not in said
    end = fl.pos_enu_m[-1, :2]
    assert 2.5 < float(np.hypot(*(end - [30.0, 0.0]))) < 6.0   # waited outside the obstacle, near the goal
    hold = [e for e in fl.events if e.kind == "mock.mode" and e["new"] == "AUTO.LOITER"]
    assert len(hold) == 1 and hold[0]["why"] == "commanded"
    assert hold[0].t < 40.0  # well before the time limit
    # held outside the obstacle, off the goal, slow at the end
    off_goal = np.hypot(fl.pos_enu_m[:, 0] - 30.0, fl.pos_enu_m[:, 1])
    assert float(off_goal.min()) > 2.5 > SHORT_DATA["mission"]["goal_tolerance_m"]
    assert float(np.linalg.norm(fl.vel_enu_m_s[-1])) < 0.5


def test_a_silent_obstacle_feed_slows_the_mission_as_in_the_daemon() -> None:
    """Detections lost 98 % of the time (a mean gap of 2.5 s at 20 Hz): the policy says the
    feed is silent and slows the mission, which the same flight with a live feed does not."""
    quiet = _short(detector={"rate_hz": 20.0, "noise_m": 0.1, "dropout": 0.98})
    opts = SimOptions(seed=3, seconds=14.0)
    lossy, live = fly(quiet, None, opts), fly(_short(), None, opts)
    kinds = [e.kind for e in lossy.daemon_events]
    assert "feed_silent" in kinds and "feed_back" in kinds
    assert "feed_silent" not in [e.kind for e in live.daemon_events]
    # less of the mission flown in the same time (x at the end of the window)
    assert float(lossy.pos_enu_m[-1, 0]) < float(live.pos_enu_m[-1, 0]) - 2.0
    assert lossy.exit_code is None and lossy.exit_reason.startswith("the simulated time ran out")


def test_the_same_seed_flies_the_same_flight() -> None:
    opts = SimOptions(seed=4, seconds=6.0)
    a, b = fly(_short(), None, opts), fly(_short(), None, opts)
    assert np.array_equal(a.t, b.t) and np.array_equal(a.pos_enu_m, b.pos_enu_m)
    assert np.array_equal(a.sp_thrust, b.sp_thrust) and [e.kind for e in a.daemon_events] == [
        e.kind for e in b.daemon_events]


def test_the_old_options_set_the_flight_config_and_are_checked() -> None:
    assert flight_config(SimOptions()) == FlightConfig(land=False)
    f = flight_config(SimOptions(hold_at_goal_s=0.5, ramp_s=2.0, idle_thrust=0.1, idle_s=1.2))
    assert (f.hold_at_goal_s, f.ramp_s, f.idle_thrust, f.proof_of_life_s) == (0.5, 2.0, 0.1, 1.2)
    assert flight_config(SimOptions(flight=FlightConfig(hold_at_goal_s=3.0))).land  # a given config is kept
    with pytest.raises(ConfigError, match="proof_of_life_s"):
        flight_config(SimOptions(idle_s=0.2))  # the daemon streams at least 1 s before OFFBOARD
