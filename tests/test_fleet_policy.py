"""The fleet's part of the tick (app.fleet, app.policy), with made-up inputs and times: the plan
published at fleet.plan_hz with the measured covariance, the neighbours taken as obstacles of
source "vehicle", the plan's phase, a coasting plan while no SMPC plan is flown."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.app.config import FleetConfig, FlightConfig, LoopConfig, controller_for_scenario
from smpc_offboard.app.fleet import FleetSide, plan_phase
from smpc_offboard.app.policy import ActiveFlight, Phase, TickInput, TickPolicy
from smpc_offboard.contracts.scenario import MissionSpec, load_scenario
from smpc_offboard.contracts.types import VehiclePlan, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.io.mavlink import px4

ROOT = Path(__file__).resolve().parents[1]
SHORT = load_scenario(ROOT / "scenarios/short.toml")
T0 = 1000.0
LINE = MissionSpec(kind="line", waypoints_enu_m=((0.0, 0.0, 5.0), (40.0, 0.0, 5.0)), speed_m_s=3.0)


def _state(t: float, pos: tuple[float, float, float] = (0.0, 0.0, 5.0),
           vel: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(t, pos, vel, frames.level_q_enu_flu(0.0), armed=True, mode="OFFBOARD", landed=False)


def _policy(fleet: FleetConfig | None = None, vid: str = "1") -> TickPolicy:
    ctl = controller_for_scenario(SHORT, {"guide.enabled": False})
    side = FleetSide(fleet or FleetConfig(), vid, ctl.horizon, ctl.mpc_dt_s)
    p = TickPolicy(LoopConfig(), FlightConfig(), 0.5, 1.5 * 9.81, fleet=side)
    mission = Mission(LINE, np.array([0.0, 0.0, 5.0]))
    p.start_flight(ActiveFlight(mission, SmpcController(ctl, mission)))
    return p


def _inp(t: float, phase: Phase = Phase.FLYING, *, state: VehicleState | None = None, mode: str = "OFFBOARD",
         neighbours: tuple[VehiclePlan, ...] = (), landed: int | None = px4.LANDED_STATE_IN_AIR) -> TickInput:
    return TickInput(t_mono=t, t_wall=T0 + t, phase=phase, state=state or _state(T0 + t), state_age_s=0.01,
                     vehicle_mode=mode, landed_state=landed, neighbours=neighbours)


def test_the_plan_is_published_at_plan_hz_with_its_covariance() -> None:
    """Ticks at 50 Hz, plans at 10 Hz: every fifth tick says the SMPC's plan, stamped at the
    tick, the covariance the tracking error's (its floor plus the placement's 0.3^2 at stage 0)."""
    p = _policy(FleetConfig(priority=7, vehicle_radius_m=0.4))
    outs = [p.tick(_inp(0.02 * k)) for k in range(50)]
    said = [k for k, o in enumerate(outs) if o.plan is not None]
    assert said == list(range(0, 50, 5))
    o = outs[10]
    assert o.plan is not None and o.result is not None
    assert (o.plan.vehicle_id, o.plan.stamp, o.plan.phase, o.plan.priority, o.plan.radius_m) == \
        ("1", T0 + 0.2, "flying", 7, 0.4)
    np.testing.assert_array_equal(o.plan.positions_enu_m, o.result.plan.positions_enu_m)
    np.testing.assert_allclose(o.plan.times_s, 0.1 * np.arange(31))
    np.testing.assert_allclose(o.plan.covs_enu_m2[0], (0.01 + 0.09) * np.eye(2), atol=1e-12)
    assert o.plan.covs_enu_m2[30, 0, 0] > o.plan.covs_enu_m2[1, 0, 0] > 0.1   # wider further out


def _head_on(t: float) -> VehiclePlan:
    """Another vehicle 12 m ahead on the path, coming at 3 m/s."""
    times = 0.1 * np.arange(31)
    pos = np.column_stack([12.0 - 3.0 * times, np.zeros(31), np.full(31, 5.0)])
    return VehiclePlan("2", T0 + t, times, pos, np.tile(0.05 * np.eye(2), (31, 1, 1)), 0.5)


def test_a_neighbours_plan_is_an_obstacle_of_the_step() -> None:
    """The same ticks with and without a vehicle coming head-on: with it, the SMPC considers it
    (source vehicle) and its plan leaves the path to pass it (keeping right: to y < 0)."""
    alone, met = _policy(), _policy()
    state = _state(T0 + 3.0, (0.0, 0.0, 5.0), (3.0, 0.0, 0.0))
    for k in range(10):
        t = 3.0 + 0.02 * k
        a = alone.tick(_inp(t, state=replace(state, t=T0 + t)))
        m = met.tick(_inp(t, state=replace(state, t=T0 + t), neighbours=(_head_on(t - 0.1),)))
    assert a.result is not None and m.result is not None
    assert a.result.diagnostics.obstacles_considered == 0 and m.result.diagnostics.obstacles_considered == 1
    y_alone, y_met = a.result.plan.positions_enu_m[20, 1], m.result.plan.positions_enu_m[20, 1]
    assert abs(y_alone) < 0.2 and y_met < -0.8, (y_alone, y_met)


@pytest.mark.parametrize(("phase", "mode", "want"), [
    (Phase.FLYING, "OFFBOARD", "flying"), (Phase.HOLDING, "OFFBOARD", "holding"),
    (Phase.EXITING, "OFFBOARD", "holding"), (Phase.LANDING, "AUTO.LAND", "landing"),
    (Phase.PASSIVE, "AUTO.LOITER", "holding"), (Phase.PASSIVE, "AUTO.LAND", "landing"),
    (Phase.PASSIVE, "POSCTL", "failsafe"), (Phase.PASSIVE, "AUTO.RTL", "failsafe")])
def test_the_plans_phase(phase: Phase, mode: str, want: str) -> None:
    assert plan_phase(phase, mode) == want


def test_no_smpc_plan_flown_the_vehicle_coasts_in_its_plan() -> None:
    """In Hold (passive, PX4 AUTO.LOITER), armed in the air: a plan at the vehicle's position
    carried at its velocity, phase holding; on the ground, no plan; in shadow, a coasting plan,
    not the SMPC's (it is not flown)."""
    p = _policy()
    st = _state(T0, (3.0, 4.0, 10.0), (1.0, 0.0, 0.0))
    out = p.tick(_inp(0.0, Phase.PASSIVE, state=st, mode="AUTO.LOITER"))
    assert out.plan is not None and out.plan.phase == "holding"
    np.testing.assert_allclose(out.plan.positions_enu_m[[0, 10, 30]], [[3.0, 4.0, 10.0], [4.0, 4.0, 10.0],
                                                                       [6.0, 4.0, 10.0]])
    on_ground = p.tick(_inp(1.0, Phase.PASSIVE, state=replace(st, t=T0 + 1.0), mode="AUTO.LOITER",
                            landed=px4.LANDED_STATE_ON_GROUND))
    assert on_ground.plan is None
    shadow = p.tick(_inp(2.0, Phase.SHADOW, state=replace(st, t=T0 + 2.0), mode="POSCTL"))
    assert shadow.result is not None and shadow.plan is not None and shadow.plan.phase == "flying"
    np.testing.assert_allclose(shadow.plan.positions_enu_m[10], [4.0, 4.0, 10.0])


def test_the_neighbours_carry_both_uncertainties() -> None:
    """A neighbour's covariance at our stages is its own plus ours (the tracking error's, with
    our placement's): two vehicles placed with sigma 1 m each are 2 m^2 apart at least."""
    ctl = controller_for_scenario(SHORT)
    side = FleetSide(FleetConfig(placement_sigma_m=1.0), "1", ctl.horizon, ctl.mpc_dt_s)
    times = 0.1 * np.arange(31)
    theirs = VehiclePlan("2", T0, times, np.tile([5.0, 0.0, 5.0], (31, 1)), np.tile((1.0 + 0.01) * np.eye(2),
                                                                                     (31, 1, 1)), 0.5)
    (pred,) = side.neighbours([theirs], T0 + 0.1, times[1:], _state(T0 + 0.1))
    assert pred.obstacle_id == "vehicle/2" and pred.source == "vehicle"
    assert pred.covs_enu_m2[0, 0, 0] >= 2.0 and pred.covs_enu_m2[0, 1, 1] >= 2.0
