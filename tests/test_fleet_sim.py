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
