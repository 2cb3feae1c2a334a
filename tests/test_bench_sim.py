"""tools.bench_sim: its timers add up and come off again, its figures are consistent."""

from __future__ import annotations

import json
from collections import defaultdict

import pytest

from smpc_offboard.core.control.controller import SmpcController
from tools import bench_sim, sim


def test_the_timers_add_up_and_are_removed() -> None:
    class Part:
        def work(self, n: int) -> int:
            return sum(range(n))

    original = Part.work
    acc: defaultdict[str, float] = defaultdict(float)
    with bench_sim.timed(((Part, "work", "w"),), acc):
        assert Part().work(10_000) == sum(range(10_000))
        first = acc["w"]
        assert first > 0.0
        Part().work(10)
        assert acc["w"] > first
    assert Part.work is original
    with pytest.raises(RuntimeError), bench_sim.timed(((Part, "work", "w"),), acc):
        raise RuntimeError("a flight that fails")
    assert Part.work is original  # restored on an error too


def test_a_short_run_reports_consistent_figures(capsys: pytest.CaptureFixture[str]) -> None:
    step, state = SmpcController.step, sim.estimated_state
    assert bench_sim.main(["scenarios/short.toml", "--seeds", "1", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert SmpcController.step is step and sim.estimated_state is state
    assert out["sim_speed_x_median"] == out["sim_speed_x"][0] > 0.5
    # the simulator runs on one thread: at most one CPU second per wall second (fewer when it
    # waits), so its speed per CPU second is at least its wall speed
    assert out["sim_cpu_speed_x_median"] == out["sim_cpu_speed_x"][0] >= 0.98 * out["sim_speed_x"][0]
    shares = out["share_pct"]
    assert shares["controller step"] > 10.0 and shares["autopilot and plant (250 Hz)"] > 5.0
    assert all(v >= 0.0 for v in shares.values())
    assert sum(shares.values()) == pytest.approx(100.0, abs=0.2)
    # the controller is one part of the flight: the speed it alone allows is above the flight's
    assert out["controller_cap_x"] > out["timed_flight_speed_x"]
    # the parts' wall ms per simulated second add up to the flight's (1000 / its speed)
    per_s = out["ms_per_sim_s"]
    assert set(per_s) == set(shares) and all(v >= 0.0 for v in per_s.values())
    assert sum(per_s.values()) == pytest.approx(1000.0 / out["timed_flight_speed_x"], rel=0.02)
    assert out["goal_ms_per_sim_s"] == 50.0
    # the caps of a free controller (its steps replayed) and a free tracker too: separate flights,
    # so only their presence is asserted here (their order is the machine's to show)
    assert out["controller_free_x"] > 0.5 and out["controller_and_tracker_free_x"] > 0.5
    # DAQP's own time is a part of the controller's step
    assert 0.0 < out["solver_own_ms_per_sim_s"] < per_s["controller step"]


def test_a_replayed_flight_is_the_flight_bit_for_bit() -> None:
    """The replay behind the caps flies the recorded trajectory (replay_speed checks positions;
    here the whole digest), and restores what it patched."""
    from smpc_offboard.contracts.scenario import load_scenario
    from smpc_offboard.core.tracking.tracker import ObstacleTracker
    from tools import digests

    sc = load_scenario("scenarios/short.toml")
    plain = sim.fly(sc, None, sim.SimOptions(seed=3))
    step, update, predictions = SmpcController.step, ObstacleTracker.update, sim._predictions
    caps = bench_sim.replay_speeds(sc, 3)
    assert SmpcController.step is step and ObstacleTracker.update is update and sim._predictions is predictions
    assert caps["controller_free_x"] > 0.0 and caps["controller_and_tracker_free_x"] > 0.0
    assert digests.digest(caps["controller_flight"]) == digests.digest(plain)
    assert digests.digest(caps["both_flight"]) == digests.digest(plain)
    assert caps["solver_own_ms_per_sim_s"] > 0.0 and len(plain.t) > 100
