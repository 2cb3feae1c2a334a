"""The controller's parts, each on its own (core/control): known answers with plain numbers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.app.config import controller_for_scenario
from smpc_offboard.contracts.scenario import MissionSpec, load_scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core.control.config import ControllerConfig, ObstacleConfig, ReferenceConfig, RiskConfig
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.control.fallback import fallback_command
from smpc_offboard.core.control.reference import IntegralAction, MissionReference, near_speed_scale
from smpc_offboard.core.control.results import Plan
from smpc_offboard.core.control.risk import FlightRisk, ObstacleRisk, RiskLedger, StageRisk
from smpc_offboard.core.control.rows import ObstacleRows, linearization_points
from smpc_offboard.core.control.shaping import CommandShaper, TickMotion
from smpc_offboard.core.frames import euler_zxy_from_quat
from smpc_offboard.core.missions import Mission

ROOT = Path(__file__).resolve().parents[1]
SHORT = load_scenario(ROOT / "scenarios/short.toml")
LINE = MissionSpec(kind="line", waypoints_enu_m=((0.0, 0.0, 5.0), (30.0, 0.0, 5.0)), speed_m_s=3.0)
STAGES = 0.1 * np.arange(31)


def _pred(oid: str, xy: tuple[float, float], r: float = 1.0, var: float = 0.25) -> ObstaclePrediction:
    return ObstaclePrediction(oid, r, np.tile(xy, (30, 1)), np.tile(var * np.eye(2), (30, 1, 1)))


# --- the reference ---------------------------------------------------------------------------
def test_near_an_obstacle_the_mission_slows_by_the_time_to_its_edge() -> None:
    """Known answers: an obstacle of radius 1, sigma 0.5, r_safe 0.5, its centre 4 m away: its
    edge 2 m beyond r_safe and one sigma. At 4 m/s that is 0.5 s, inside slow_within_s = 1 s:
    scale 0.5, floored at 0.7; at 2 m/s, 1 s: no slowing; none without obstacles or when off."""
    p0, near = np.array([0.0, 0.0, 5.0]), [_pred("a", (4.0, 0.0), r=1.0, var=0.25)]
    assert near_speed_scale(1.0, 0.7, p0, np.array([4.0, 0.0, 0.0]), near, 0.5) == pytest.approx(0.7)
    assert near_speed_scale(1.0, 0.1, p0, np.array([0.0, 4.0, 1.0]), near, 0.5) == pytest.approx(0.5)
    assert near_speed_scale(1.0, 0.7, p0, np.array([2.0, 0.0, 0.0]), near, 0.5) == pytest.approx(1.0)
    assert near_speed_scale(1.0, 0.7, p0, np.array([4.0, 0.0, 0.0]), [], 0.5) == 1.0
    assert near_speed_scale(0.0, 0.7, p0, np.array([4.0, 0.0, 0.0]), near, 0.5) == 1.0


def test_progress_leads_the_vehicle_by_at_most_lead_s_and_slows_with_the_scale() -> None:
    mission = Mission(LINE, (0.0, 0.0, 5.0))        # already at height: the path starts here
    ref = MissionReference(ReferenceConfig(lead_s=1.0), mission, STAGES)
    first = ref.step(np.array([0.0, 0.0, 5.0]), 0.0, 1.0)
    assert first.progress_s == pytest.approx(0.0, abs=1e-9)
    for _ in range(100):                            # the vehicle stays put for 2 s
        r = ref.step(np.array([0.0, 0.0, 5.0]), 0.02, 1.0)
    assert r.progress_s == pytest.approx(1.0, abs=1e-9)   # held at the lead, never runs away
    slowed = MissionReference(ReferenceConfig(lead_s=5.0), mission, STAGES)
    slowed.step(np.array([0.0, 0.0, 5.0]), 0.0, 1.0)
    r = slowed.step(np.array([0.0, 0.0, 5.0]), 0.5, 0.5)
    assert r.progress_s == pytest.approx(0.25) and r.vel_enu_m_s[0, 0] == pytest.approx(1.5)  # half speed


def test_yaw_turns_at_its_rate_and_the_cross_track_pull_is_clamped() -> None:
    mission = Mission(LINE, (0.0, 0.0, 5.0))
    cfg = ReferenceConfig(yaw_policy="fixed", yaw_enu_rad=1.0, yaw_rate_limit_rad_s=0.5, cross_track_max_m=1.0)
    ref = MissionReference(cfg, mission, STAGES)
    ref.yaw_enu_rad = 0.0
    r = ref.step(np.array([0.0, -9.0, 5.0]), 0.1, 1.0)
    assert r.yaw_enu_rad == pytest.approx(0.05)
    np.testing.assert_allclose(r.pos_rel_m[:, 1], 1.0)     # 9 m off the path: pulled back by 1 m
    np.testing.assert_allclose(r.pos_enu_m[:, 1], 0.0)     # the reference itself stays on the path


def test_integral_action_freezes_when_held_on_the_ground_or_far() -> None:
    ia = IntegralAction(ReferenceConfig(integral_limit=0.3, integral_freeze_distance_m=1.5))
    err = np.array([1.0, 0.0, -1.0])
    assert not ia.update(err, 0.1, airborne=True, held=False)
    np.testing.assert_allclose(ia.integral, [0.1, 0.0, -0.1])
    assert ia.update(err, 0.1, airborne=False, held=False) and ia.update(err, 0.1, airborne=True, held=True)
    assert ia.update(np.array([2.0, 0.0, 0.0]), 0.1, airborne=True, held=False)   # beyond 1.5 m
    for _ in range(10):
        ia.update(err, 0.1, airborne=True, held=False)
    np.testing.assert_allclose(ia.integral, [0.3, 0.0, -0.3])                      # clamped


# --- the rows --------------------------------------------------------------------------------
def test_rows_keep_the_nearest_remember_sides_and_tighten_by_delta() -> None:
    rows = ObstacleRows(ObstacleConfig(r_safe_m=0.5), max_obstacles=2, n_stages=30)
    lin = np.tile([0.0, 0.0], (30, 1))
    preds = [_pred("far", (40.0, 0.0)), _pred("near", (5.0, 0.5)), _pred("mid", (10.0, -0.5))]
    geo = rows.geometry(preds, lin, np.zeros(2), np.array([1.0, 0.0]))
    assert geo.ids == ("near", "mid") and list(geo.selected) == [1, 2]
    assert rows.sides == {"near": -1.0, "mid": 1.0}          # each passed on the side the vehicle is
    np.testing.assert_allclose(geo.sigma_obstacle, 0.5)      # var 0.25 along every normal
    b_rel, b_world, base = rows.offsets(geo, np.array([0.5, 0.0227501319]), np.zeros(2), np.zeros(2), STAGES[1:])
    # delta 0.5: no back-off (r_obs + r_safe beyond the mean); Phi^-1(1 - 0.02275) sigma = 2 x 0.5 = 1 m more
    am = np.einsum("knj,knj->kn", geo.normals, geo.means)
    np.testing.assert_allclose(b_world - am, [[1.5] * 30, [2.5] * 30], atol=1e-6)
    np.testing.assert_allclose(base - am, 1.0)
    np.testing.assert_allclose(b_rel, b_world)               # the vehicle at the origin


def test_linearization_points_follow_the_previous_plan_shifted() -> None:
    pos = np.zeros((31, 3))
    pos[:, 0] = np.arange(31.0)
    plan = Plan(10.0, 0.1, pos, np.zeros((31, 3)), np.zeros((30, 3)), np.zeros((31, 3)))
    lin = linearization_points(ObstacleConfig(), plan, 10.05, np.array([-3.0, 0.0]), 30)
    np.testing.assert_allclose(lin[:3, 0], [1.5, 2.5, 3.5])
    assert lin[-1, 0] == 30.0
    np.testing.assert_array_equal(linearization_points(ObstacleConfig(linearization="current"), plan, 10.05,
                                                       np.array([-3.0, 0.0]), 30), np.tile([-3.0, 0.0], (30, 1)))
    np.testing.assert_array_equal(linearization_points(ObstacleConfig(), plan, 12.0, np.array([-3.0, 0.0]), 30)[0],
                                  [-3.0, 0.0])   # a plan older than a second is not used


# --- the risk --------------------------------------------------------------------------------
def _geometry(xs: tuple[float, ...], var: float = 0.25) -> object:
    rows = ObstacleRows(ObstacleConfig(), max_obstacles=10, n_stages=30)
    return rows.geometry([_pred(f"o{i}", (x, 0.0), var=var) for i, x in enumerate(xs)],
                         np.tile([0.0, -3.0], (30, 1)), np.array([0.0, -3.0]), np.array([1.0, 0.0]))


def test_the_ledger_sums_the_next_stages_collision_probability_and_counts_encounters() -> None:
    led = RiskLedger(initial_boundary_steps=10.0)
    boundary = np.zeros((2, 30), dtype=bool)
    boundary[0, :5] = True
    led.record(("a", "b"), boundary, np.array([0.0, 1.0]), np.array([1.0, 1.0]), steps=0.2)
    # margin 0: probability 1/2; margin sigma: 1 - Phi(1); per tick of 0.2 MPC steps
    assert led.spent == pytest.approx(0.2 * (0.5 + 0.158655254), rel=1e-8)
    assert led.encounters["a"].flown == pytest.approx(0.2) and led.encounters["a"].total == 10.0
    assert led.total_of("b") == 10.0 and led.total_of("unseen") == 10.0
    led.record(("a",), np.ones((1, 30), dtype=bool), np.array([5.0]), np.array([1.0]), steps=1.0)
    assert led.encounters["a"].total == pytest.approx(31.2) and "b" not in led.encounters


def test_stage_obstacle_and_flight_allocations() -> None:
    geo = _geometry((5.0, 15.0))
    assert np.all(StageRisk(RiskConfig(delta=0.07)).deltas(geo, 0.0) == 0.07)     # type: ignore[arg-type]
    led = RiskLedger(initial_boundary_steps=10.0)
    obstacle = ObstacleRisk(RiskConfig(mode="obstacle", per_obstacle=0.01, delta=0.5), 0.0, led)
    # r_safe 0: the row delta is the per-step collision probability, the budget over 10 steps
    np.testing.assert_allclose(obstacle.deltas(geo, 0.0), 0.001, rtol=1e-9)    # type: ignore[arg-type]
    mission = Mission(LINE, (0.0, 0.0, 5.0))
    flight = FlightRisk(RiskConfig(mode="flight", per_flight=0.02, reserve=0.5, delta=0.5, gap_width_m=0.0,
                                   flight_encounter_s=1.0), 0.0, 0.1, mission, RiskLedger())
    d = flight.deltas(geo, 0.0)                                                 # type: ignore[arg-type]
    # 0.01 for the plan, over two obstacles' assumed 10 steps each
    assert flight.step_risk == pytest.approx(0.01 / 20) and np.allclose(d, 0.01 / 20)


def test_the_gap_floor_keeps_a_strip_open() -> None:
    """Two obstacles of radius 1 with 4 m between their edges, r_safe 0.5, a 1 m strip: each
    may back off (4 - 1 - 1) / 2 = 1 m, so its delta is no smaller than 1 - Phi(1 / sigma), up to
    gap_delta_max: a gap that needs more stays closed (the budget's share at most gap_delta_max)."""
    rows = ObstacleRows(ObstacleConfig(r_safe_m=0.5), max_obstacles=10, n_stages=30)
    geo = rows.geometry([_pred("a", (10.0, 3.0)), _pred("b", (10.0, -3.0))], np.tile([0.0, 0.0], (30, 1)),
                        np.zeros(2), np.array([1.0, 0.0]))
    mission = Mission(LINE, (0.0, 0.0, 5.0))
    from scipy.stats import norm

    for cap, want in ((0.5, norm.sf(1.0 / 0.5)), (0.01, 0.01)):
        flight = FlightRisk(RiskConfig(mode="flight", per_flight=1e-6, delta=0.5, gap_width_m=1.0, gap_delta_max=cap),
                            0.5, 0.1, mission, RiskLedger())
        np.testing.assert_allclose(flight.deltas(geo, 0.0), want, rtol=1e-9)


# --- shaping and the fallback ---------------------------------------------------------------
def test_shaping_tilt_rate_and_thrust() -> None:
    cfg = controller_for_scenario(SHORT)
    sh = CommandShaper(cfg)
    still = TickMotion(np.array([0.0, 0.0, 10.0]), np.zeros(3), 0.02)
    sp, why = sh.setpoint(np.array([0.0, 0.0, 0.0]), 0.0, still)
    assert why == "" and sp.thrust_normalized == pytest.approx(cfg.hover_thrust_normalized)
    sp, _ = sh.setpoint(np.array([1.0, 0.0, 0.0]), 0.0, still)              # a step in roll
    phi = euler_zxy_from_quat(sp.q_enu_flu)[0]
    assert phi == pytest.approx(cfg.bounds.max_tilt_rate_rad_s * 0.02, abs=1e-6)   # at its rate
    for _ in range(100):
        sp, _ = sh.setpoint(np.array([1.0, 1.0, 50.0]), 0.0, still)
    phi, theta, _ = euler_zxy_from_quat(sp.q_enu_flu)
    assert math.hypot(phi, theta) <= cfg.bounds.max_tilt_rad + 1e-9           # inside the tilt cone
    assert sp.thrust_normalized <= cfg.bounds.max_thrust_normalized + 1e-12     # under the cap


def test_fallback_shifts_the_plan_then_brakes() -> None:
    cfg = controller_for_scenario(SHORT)
    inputs = np.zeros((30, 3))
    inputs[:, 0] = np.arange(30) * 0.01
    plan = Plan(1.0, 0.1, np.zeros((31, 3)), np.zeros((31, 3)), inputs, np.zeros((31, 3)))
    which, cmd, _ = fallback_command(cfg, plan, 1, 1.3, np.zeros(3), 0.0)
    assert which == "shifted" and cmd[0] == pytest.approx(0.03)              # the plan's input 0.3 s on
    which, cmd, _ = fallback_command(cfg, plan, cfg.max_failures, 1.3, np.array([3.0, 0.0, 0.0]), 0.0)
    assert which == "brake" and cmd[1] == pytest.approx(-math.radians(15.0))  # pitch back, at most 15 deg


# --- the controller that wires them -----------------------------------------------------------
def _fly(ctl: SmpcController, n: int) -> list[np.ndarray]:
    out, preds = [], [_pred("o1", (8.0, 0.3)), _pred("o2", (16.0, -0.3))]
    for i in range(n):
        t = 0.02 * i
        st = VehicleState(t, [0.06 * i, 0.01 * i, 5.0], [3.0, 0.5, 0.0], [1, 0, 0, 0], armed=True, landed=False)
        r = ctl.step(t, st, preds)
        out.append(np.concatenate([r.setpoint.q_enu_flu, [r.setpoint.thrust_normalized, r.diagnostics.risk_spent],
                                   r.plan.positions_enu_m.ravel()]))
    return out


def test_reset_gives_a_controller_that_flies_like_a_new_one() -> None:
    cfg = controller_for_scenario(SHORT)
    mission = Mission(SHORT.mission, (0.0, 0.0, 5.0))
    used = SmpcController(cfg, mission)
    _fly(used, 80)
    used.reset()
    again, fresh = _fly(used, 60), _fly(SmpcController(cfg, mission), 60)
    for a, b in zip(again, fresh, strict=True):
        np.testing.assert_array_equal(a, b)
    assert used.ledger.spent > 0.0 and used.memory.plan is not None


def test_the_default_configuration_is_what_the_docs_say() -> None:
    cfg = ControllerConfig()
    assert (cfg.risk.mode, cfg.risk.per_flight, cfg.reference.cross_track_max_m, cfg.obstacles.r_safe_m) == (
        "flight", 0.01, 1.0, 0.5)


def test_the_slowing_takes_each_covariance_by_its_largest_axis() -> None:
    """A tilted covariance (the closed form of a 2x2's largest eigenvalue against numpy's): the
    clearance is the centre distance less radius, r_safe and the largest axis's sigma."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        m = rng.normal(size=(2, 2))
        cov = m @ m.T
        pred = ObstaclePrediction("t", 1.0, np.tile([6.0, 1.0], (30, 1)), np.tile(cov, (30, 1, 1)))
        clear = float(np.hypot(6.0, 1.0)) - 1.0 - 0.5 - float(np.sqrt(np.linalg.eigvalsh(cov)[-1]))
        want = min(1.0, max(0.01, clear / 4.0))
        got = near_speed_scale(1.0, 0.01, np.zeros(3), np.array([4.0, 0.0, 0.0]), [pred], 0.5)
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
