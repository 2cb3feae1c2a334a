"""The in-process fleet (tools.fleet_sim): the antipodal swap flown by each vehicle's own
daemon policy and procedure, the plans through a modelled network with delay and loss."""

from __future__ import annotations

from pathlib import Path

import pytest

from smpc_offboard.contracts.scenario import load_scenario
from tools.fleet_sim import FleetOptions, fly
from tools.sim import SimOptions

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def swap() -> dict:
    world = load_scenario(ROOT / "scenarios/env1.toml")
    fopts = FleetOptions(vehicles=2, circle_radius_m=12.0, obstacles=False, delay_s=0.3, loss=0.2)
    return fly(world, None, SimOptions(seed=1, seconds=45.0), fopts).summary()


def test_two_vehicles_swap_with_late_and_lost_plans_without_meeting(swap: dict) -> None:
    """Head on at one height, plans 300 ms late and a fifth of them lost: both reach the
    opposite point, never closer than their two radii (0.5 m each) and with room to spare."""
    assert swap["goals"] == 2 and swap["vv_collisions"] == 0 and swap["collisions"] == 0
    assert swap["min_separation_m"] > 1.5, swap["min_separation_m"]
    net = swap["network"]
    assert net["sent"] > 300 and net["delivered"] + net["lost"] == net["sent"]
    assert 0.15 < net["lost"] / net["sent"] < 0.25   # 20 % loss, ~600 copies: 4 sigma either side


def test_a_fleet_flight_is_deterministic_for_its_seed(swap: dict) -> None:
    world = load_scenario(ROOT / "scenarios/env1.toml")
    fopts = FleetOptions(vehicles=2, circle_radius_m=12.0, obstacles=False, delay_s=0.3, loss=0.2)
    again = fly(world, None, SimOptions(seed=1, seconds=45.0), fopts).summary()
    for k in ("goal_time_s", "min_separation_m", "network", "vv_collisions"):
        assert again[k] == swap[k], k


def test_the_fleet_flies_on_when_its_first_vehicle_has_ended(monkeypatch: pytest.MonkeyPatch) -> None:
    """The fleet's clock is a vehicle still flying: when vehicle 1 ends early (its procedure made
    to end at 5 s), vehicle 2 flies on to its goal and the flight ends (before, the clock was
    vehicle 1's autopilot, which stops stepping when it ends: the loop never finished)."""
    import tools.fleet_sim as fs

    made = fs._make

    def make(i: int, *args: object) -> object:
        v = made(i, *args)  # type: ignore[arg-type]
        if i == 0:
            real = v.side.step_procedure

            def step(ap: object, t: float, *rest: object) -> bool:
                return t > fs.T0 + 5.0 or bool(real(ap, t, *rest))  # type: ignore[arg-type]

            monkeypatch.setattr(v.side, "step_procedure", step)
        return v

    monkeypatch.setattr(fs, "_make", make)
    world = load_scenario(ROOT / "scenarios/env1.toml")
    fopts = FleetOptions(vehicles=2, circle_radius_m=8.0, obstacles=False, delay_s=0.0, loss=0.0)
    s = fs.fly(world, None, SimOptions(seed=2, seconds=60.0), fopts).summary()
    v1, v2 = s["per_vehicle"]
    assert not v1["goal_reached"] and v2["goal_reached"], (v1, v2)
    assert 10.0 < s["sim_s"] < 60.0, s["sim_s"]
