from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from smpc_offboard.app.config import controller_for_scenario as config_for
from smpc_offboard.contracts.scenario import MissionSpec, load_scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.frames import euler_zxy_from_quat
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.model import PredictionModel, QuadParams
from smpc_offboard.core.qp import (
    ClarabelBackend,
    CondensedQp,
    DaqpBackend,
    OsqpBackend,
    QpBounds,
    QpForm,
    QpSolution,
    QpWeights,
    SmpcProblem,
    SparseQp,
    make_qp,
    resolve_blocks,
)
from tools.eq3loop import run

ROOT = Path(__file__).resolve().parents[1]
SHORT = load_scenario(ROOT / "scenarios/short.toml")
BIG = 1e6


def _free_qp(kind: str, backend: object) -> QpForm:
    model = PredictionModel(kind, QuadParams())
    # the paper's QP: no command rows that bind, no penalty on the change between inputs
    wide = QpBounds(max_tilt_rad=1.5, acc_z_range_m_s2=(-BIG, BIG), max_moment_n_m=(BIG, BIG, BIG),
                    max_thrust_normalized=1.0, max_tilt_rate_rad_s=1e3, max_acc_z_rate_m_s3=1e4)
    w = QpWeights(r_att_rate=0.0, r_thrust_rate=0.0)
    pr = SmpcProblem(model, 20, 0.1, 2, w, wide, hover_thrust_normalized=0.3)
    qp = make_qp(pr, backend)  # type: ignore[arg-type]
    qp.set_soft_bounds(np.full((20, pr.layout.n_soft), -BIG), np.full((20, pr.layout.n_soft), BIG))
    qp.set_reference(np.zeros((21, pr.nz)), np.zeros((20, pr.nu)))
    qp.set_affine(np.zeros((20, pr.nz)))
    return qp


def _sparse_twin(qp: QpForm) -> SparseQp:
    """The sparse form of the same problem with the same per-step values (Clarabel behind it)."""
    twin = SparseQp(qp.problem, ClarabelBackend())
    twin.load(qp)
    return twin


@pytest.mark.parametrize("kind", ["attitude", "full"])
@pytest.mark.parametrize("psi", [0.0, 0.9])
@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_unconstrained_mpc_is_lqr(kind: str, psi: float, solver: str) -> None:
    """Constant reference, no active bound: u0 = -K e0 and cost = e0' P e0 (Riccati)."""
    backend = (OsqpBackend(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, polish=True) if solver == "osqp"
               else DaqpBackend(primal_tol=1e-10))
    qp = _free_qp(kind, backend)
    assert isinstance(qp, CondensedQp if solver == "daqp" else SparseQp)
    qp.set_yaw(psi)
    rng = np.random.default_rng(7)
    e0 = rng.normal(0, 0.5, qp.problem.nz)
    qp.set_initial(e0)
    sol = qp.solve()
    assert sol.ok and sol.x is not None
    k = qp.problem.lqr_gain(psi)
    np.testing.assert_allclose(qp.inputs(sol.x)[0], -k @ e0, rtol=1e-4, atol=1e-5)
    cost = sol.objective + qp.constant_cost()
    assert cost == pytest.approx(float(e0 @ qp.p_terminal @ e0), rel=1e-5)


@pytest.mark.parametrize("kind", ["attitude", "full"])
def test_yaw_turns_the_model_and_leaves_the_hessian(kind: str) -> None:
    """The model at yaw psi is the yaw-0 model in a turned frame, so a yaw change rotates the
    condensed matrices instead of re-discretizing (and the Hessian stays as it is)."""
    qp = _free_qp(kind, DaqpBackend())
    assert isinstance(qp, CondensedQp)
    pr = qp.problem
    qp.set_yaw(0.0)
    h0 = qp.hessian.copy()
    rng = np.random.default_rng(1)
    for psi in (0.4, -2.2, 3.0):
        t = pr.yaw_rotation(psi)
        az, bz = pr.augmented(psi)            # discretized at psi from scratch
        az0, bz0 = pr.augmented(0.0)
        np.testing.assert_allclose(az, t @ az0 @ t.T, atol=1e-12)
        np.testing.assert_allclose(bz, t @ bz0, atol=1e-12)
        qp.set_yaw(psi)
        np.testing.assert_allclose(qp.p_terminal, pr.terminal_cost(psi), rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(qp.hessian, h0)
        # the condensed prediction at psi equals the direct product of the matrices at psi
        z0, v = rng.normal(size=pr.nz), rng.normal(size=pr.n_moves * pr.nu)
        z = qp.prediction(z0, v)
        np.testing.assert_allclose(z[1], az @ z0 + bz @ v[:pr.nu], atol=1e-12)
        np.testing.assert_allclose(z[2], az @ z[1] + bz @ v[pr.nu:2 * pr.nu], atol=1e-12)


def test_condensed_solves_stay_exact_through_a_turn() -> None:
    """A waypoint mission that turns 90 deg (the yaw follows the path, the condensed matrices
    are turned every tick of the turn) past an obstacle inside the corner: every 10th step's DAQP
    solution has Clarabel's objective on the same sparse QP, and the turn really happened."""
    mission = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 5.0), (12.0, 0.0, 5.0), (12.0, 12.0, 5.0)),
                          speed_m_s=2.5)
    sc = replace(SHORT, mission=mission)
    ctl = SmpcController(replace(config_for(sc), solver="daqp"), Mission(mission, (0.0, 0.0, 0.0)))
    corner = ObstaclePrediction("c", 1.0, np.tile([11.0, 1.2], (30, 1)), np.tile(0.2 * np.eye(2), (30, 1, 1)))
    yaws, checked, active = [], 0, 0
    pos, vel = np.array([0.0, 0.0, 5.0]), np.zeros(3)
    for i in range(400):
        t = 0.02 * i
        st = VehicleState(t, pos, vel, [1, 0, 0, 0], armed=True)
        r = ctl.step(t, st, [corner])
        assert r.diagnostics.ok
        yaws.append(r.diagnostics.yaw_enu_rad)
        active += r.diagnostics.obstacle_rows_active > 0
        # follow the plan (a perfect tracker of the MPC's own prediction)
        pos, vel = r.plan.positions_enu_m[1] * 0.2 + pos * 0.8, r.plan.velocities_enu_m_s[1]
        if i % 10 == 0:
            sol = ctl.qp.last_solution
            assert sol is not None and sol.x is not None
            exact = _sparse_twin(ctl.qp).solve()
            assert exact.ok and sol.objective == pytest.approx(exact.objective, rel=1e-5, abs=1e-4)
            checked += 1
    assert checked == 40
    assert max(yaws) - min(yaws) > 1.5 and active > 100  # it turned 90 deg with the obstacle in play


def test_condensed_form_takes_any_known_terms() -> None:
    """Known terms c in every state (not only the integrators, as the controller sets them):
    the condensed solve at a turned yaw matches Clarabel on the sparse form."""
    rng = np.random.default_rng(5)
    c = rng.normal(0, 0.05, (20, 11))
    z0 = rng.normal(0, 0.5, 11)
    sols = []
    # Clarabel 0.11 stops with InsufficientProgress at 1e-9 on these 1e6-wide bounds
    for backend in (DaqpBackend(primal_tol=1e-9), ClarabelBackend(tol=1e-8)):
        qp = _free_qp("attitude", backend)
        qp.set_yaw(0.7)
        qp.set_affine(c)
        qp.set_initial(z0)
        sols.append(qp.solve())
    assert sols[0].ok and sols[1].ok
    assert sols[0].objective == pytest.approx(sols[1].objective, rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(sols[0].x, sols[1].x, atol=1e-5)


def _problem_step(backend: object, seed: int = 2) -> tuple[SmpcController, QpSolution]:
    sc = load_scenario(ROOT / "scenarios/env1.toml")
    cfg = config_for(sc)
    ctl = SmpcController(cfg, Mission(sc.mission, sc.vehicle.start_enu_m), backend)  # type: ignore[arg-type]
    st = VehicleState(0.0, [-28.0, 25.3, 9.5], [3.0, 0.2, -0.1], [1, 0, 0, 0], armed=True)
    rng = np.random.default_rng(seed)
    preds = [ObstaclePrediction(o.id, o.radius_m, np.tile(o.center_enu_m, (30, 1)) + rng.normal(0, .1, (30, 2)),
                                np.tile(np.eye(2), (30, 1, 1))) for o in sc.obstacles]
    ctl.step(0.0, st, preds)
    ctl.step(0.02, st, preds)
    sol = ctl.qp.solve()
    return ctl, sol


@pytest.mark.parametrize("seed", [2, 3])
def test_qp_matches_an_independent_solver(seed: int) -> None:
    """Sparse OSQP (polished), condensed DAQP and Clarabel agree on the same SMPC QP."""
    ctl_o, sol_o = _problem_step(OsqpBackend(eps_abs=1e-7, eps_rel=1e-7, max_iter=100000, polish=True), seed)
    ctl_d, sol_d = _problem_step(DaqpBackend(primal_tol=1e-9), seed)
    ctl_c, sol_c = _problem_step(ClarabelBackend(), seed)
    assert sol_o.ok and sol_c.ok and sol_d.ok
    assert sol_o.objective == pytest.approx(sol_c.objective, rel=1e-4, abs=1e-4)
    assert sol_d.objective == pytest.approx(sol_c.objective, rel=1e-4, abs=1e-4)
    assert isinstance(ctl_d.qp, CondensedQp) and isinstance(ctl_o.qp, SparseQp)
    assert ctl_d.qp.rows_used < ctl_o.qp.n_rows  # the condensed solve used a subset of rows...
    for ctl, sol in ((ctl_o, sol_o), (ctl_d, sol_d), (ctl_c, sol_c)):  # ...and still satisfies them all
        twin = _sparse_twin(ctl.qp)
        ax = twin.A @ sol.x
        viol = np.maximum(twin.l - ax, 0) + np.maximum(ax - twin.u, 0)
        assert float(np.max(viol)) < 1e-4
    # obstacle rows were really in play
    assert ctl_c.qp.obstacle_slacks(sol_c.x).shape[0] == 10


def test_boxed_in_drone_gets_finite_bounded_flagged_setpoint() -> None:
    mission = Mission(SHORT.mission, SHORT.vehicle.start_enu_m)
    ctl = SmpcController(config_for(SHORT), mission)
    p = np.array([10.0, 0.0, 5.0])
    ring = [ObstaclePrediction(f"b{i}", 2.0, np.tile(p[:2] + 2.5 * np.array([np.cos(a), np.sin(a)]), (30, 1)),
                               np.tile(np.eye(2), (30, 1, 1)))
            for i, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False))]
    st = VehicleState(0.0, p, [0, 0, 0], [1, 0, 0, 0], armed=True)
    for i in range(3):
        r = ctl.step(0.02 * i, st, ring)
    sp = r.setpoint
    assert np.all(np.isfinite(sp.q_enu_flu)) and 0.0 <= sp.thrust_normalized <= 1.0
    assert r.diagnostics.obstacle_slack_max > 0.5  # flagged: the constraints had to give
    assert r.diagnostics.obstacles_considered == 8


class FailingBackend:
    name = "failing"

    def __init__(self, good: int) -> None:
        self.inner = OsqpBackend()
        self.good = good

    def setup(self, *a: object) -> None:
        self.inner.setup(*a)  # type: ignore[arg-type]

    def update(self, *a: object) -> None:
        self.inner.update(*a)  # type: ignore[arg-type]

    def solve(self) -> QpSolution:
        if self.good > 0:
            self.good -= 1
            return self.inner.solve()
        return QpSolution(None, False, "primal infeasible", 0, 0.0, np.nan)


def test_solver_failure_falls_back_never_nan() -> None:
    mission = Mission(SHORT.mission, SHORT.vehicle.start_enu_m)
    ctl = SmpcController(config_for(SHORT, {"max_failures": 3}), mission, FailingBackend(good=2))
    modes = []
    for i in range(30):  # the brake turns the attitude at its rate limit: ~0.5 s to lean back
        st = VehicleState(0.02 * i, [2.0, 0.0, 5.0], [2.0, 0.5, 0.0], [1, 0, 0, 0], armed=True)
        r = ctl.step(0.02 * i, st, [])
        modes.append(r.diagnostics.fallback)
        assert np.all(np.isfinite(r.setpoint.q_enu_flu)) and np.isfinite(r.setpoint.thrust_n)
    assert modes[:2] == ["none", "none"]
    assert modes[2:4] == ["shifted", "shifted"]
    assert set(modes[4:]) == {"brake"}
    # braking: the thrust leans against the velocity, by the brake's 15 deg at most
    thrust_dir = Rotation.from_quat(np.roll(r.setpoint.q_enu_flu, -1)).apply([0.0, 0.0, 1.0])
    assert float(thrust_dir[:2] @ np.array([2.0, 0.5])) / np.hypot(2.0, 0.5) < -0.2
    assert float(thrust_dir[2]) > np.cos(np.radians(15.5))


def test_from_the_ground_below_the_floor_feasible_and_climbs() -> None:
    cfg = config_for(SHORT)
    res = run(SHORT, cfg, 6.0, seed=0, keep_diag=True)
    assert all(d.ok for d in res.diag)  # type: ignore[attr-defined]
    assert res.pos[-1, 2] > 3.0 and res.pos[0, 2] < 0.1


def _hold_spec(goal: tuple[float, float, float]) -> MissionSpec:
    return MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 5.0), goal), speed_m_s=2.0)


def test_mass_mismatch_no_steady_state_error() -> None:
    """Plant 10 % heavier than the model: integral action removes the offset."""
    sc = replace(SHORT, mission=_hold_spec((4.0, 0.0, 5.0)), obstacles=())
    cfg = config_for(sc)
    heavy = replace(cfg.params, mass_kg=cfg.params.mass_kg * 1.1)
    res = run(sc, cfg, 30.0, plant_params=heavy)
    err = np.linalg.norm(res.pos[-100:] - np.array([4.0, 0.0, 5.0]), axis=1)
    assert float(np.max(err)) < 0.05, err.max()
    # without the integrator the same mismatch leaves an offset
    noint = replace(cfg, reference=replace(cfg.reference, integral_limit=0.0))
    res0 = run(sc, noint, 30.0, plant_params=heavy)
    assert abs(res0.pos[-1, 2] - 5.0) > 0.1


def test_obstacle_dead_ahead_is_passed_not_braked_for() -> None:
    sc = replace(SHORT, obstacles=())
    obs = [("dead", np.array([15.0, 0.0]), 2.0, np.eye(2) * 0.25)]
    res = run(sc, config_for(sc), 22.0, obstacle_override=obs)
    assert res.goal_reached and res.collisions == 0
    near = np.abs(res.pos[:, 0] - 15.0) < 4.0
    speed = np.linalg.norm(np.diff(res.pos[:, :2], axis=0), axis=1) * 50.0
    assert float(np.min(speed[near[1:]])) > 1.0  # kept moving past it
    assert float(np.max(np.abs(res.pos[near, 1]))) > 2.5  # went round


def test_detour_ends_without_integrator_overshoot() -> None:
    """The hold point blocked for 5 s by an obstacle, then freed: no overshoot > 0.5 m."""
    goal = np.array([10.0, 0.0, 5.0])
    sc = replace(SHORT, mission=_hold_spec(tuple(goal)), obstacles=())  # type: ignore[arg-type]
    t_free = 12.0

    def schedule(t: float) -> list:
        if 7.0 <= t < t_free:
            return [("block", goal[:2].copy(), 1.5, np.eye(2) * 0.05)]
        return []

    res = run(sc, config_for(sc), 30.0, schedule=schedule, keep_diag=True)
    after = res.t >= t_free
    blocked = (res.t > 8.0) & (res.t < t_free)
    assert float(np.min(np.linalg.norm(res.pos[blocked, :2] - goal[:2], axis=1))) > 1.5  # held off
    p_after = res.pos[after]
    approach = (goal - p_after[0]) / np.linalg.norm(goal - p_after[0])
    overshoot = float(np.max((p_after - goal) @ approach))
    assert overshoot < 0.5, overshoot
    frozen = [d.integral_frozen for d, t in zip(res.diag, res.t) if 8.0 < t < t_free]
    assert np.mean(frozen) > 0.9  # the integrators did not wind up while held off
    assert np.linalg.norm(res.pos[-1] - goal) < 0.2


def test_controller_config_rejects_bad_values() -> None:
    from smpc_offboard.contracts.tomlconf import ConfigError, load_section

    with pytest.raises(ConfigError) as e:
        load_section(ControllerConfig, {"delta": 0.9, "horizon": 1, "modle": "x"})
    keys = {k for k, _ in e.value.problems}
    assert {"delta", "horizon", "modle"} <= keys


def test_full_model_flies_the_short_scenario() -> None:
    """The paper's 12-state model, setpoint led by the attitude loop's lag: goal, no collision."""
    res = run(SHORT, config_for(SHORT, {"model": "full"}), 20.0, seed=2)
    assert res.goal_reached and res.collisions == 0 and res.fallbacks == 0
    airborne = res.pos[:, 2] > 4.0
    before = airborne & (res.pos[:, 0] < 9.0)
    assert float(np.max(np.abs(res.pos[before, 1]))) < 0.6  # no weaving before the obstacle
    # after it, back to the path without weaving: |y| shrinks (the reference's cross-track
    # clamp pulls at about 1 m/s), never overshoots to the other side, and is on the path at the goal
    y = res.pos[airborne & (res.pos[:, 0] > 21.0), 1]
    side = np.sign(y[0])
    assert abs(y[0]) > 1.0 and np.all(np.diff(np.abs(y)) < 0.02) and float(np.max(-side * y)) < 0.3, y[[0, -1]]
    assert abs(float(y[-1])) < 0.3


def test_auto_solver_choice() -> None:
    from smpc_offboard.core.control.controller import resolve_solver

    assert resolve_solver(ControllerConfig()) == "daqp"                        # 7 blocks x 3 = 21 inputs
    assert resolve_solver(ControllerConfig(horizon=50)) == "daqp"              # still 7 blocks
    free = ControllerConfig(input_blocks=())                                    # an input per stage
    assert resolve_solver(free) == "daqp"                                       # attitude, N = 30: 90 inputs
    assert resolve_solver(replace(free, horizon=50)) == "osqp"                  # 150 inputs
    assert resolve_solver(replace(free, model="full")) == "daqp"                # 120 inputs
    assert resolve_solver(replace(free, model="full", horizon=50)) == "osqp"
    assert resolve_solver(ControllerConfig(solver="osqp")) == "osqp"


def test_move_blocks_fit_the_horizon() -> None:
    blocks = ControllerConfig().input_blocks
    assert resolve_blocks((), 4) == (1, 1, 1, 1)
    assert resolve_blocks(blocks, 30) == (1, 1, 2, 3, 5, 8, 10)
    assert resolve_blocks(blocks, 20) == (1, 1, 2, 3, 5, 8)          # cut where the horizon ends
    assert resolve_blocks(blocks, 11) == (1, 1, 2, 3, 4)
    assert resolve_blocks(blocks, 50) == (1, 1, 2, 3, 5, 8, 30)      # the last one stretched
    with pytest.raises(ValueError, match=">= 1"):
        resolve_blocks((2, 0), 5)


@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_blocked_inputs_are_held_over_their_block(solver: str) -> None:
    backend = (OsqpBackend(eps_abs=1e-7, eps_rel=1e-7, max_iter=100000, polish=True) if solver == "osqp"
               else DaqpBackend(primal_tol=1e-9))
    ctl, sol = _problem_step(backend)
    assert sol.ok and sol.x is not None
    u = ctl.qp.inputs(sol.x)
    start = 0
    for n in ctl.problem.blocks:
        np.testing.assert_allclose(u[start:start + n], np.tile(u[start], (n, 1)), atol=1e-6)
        start += n
    assert start == 30 and len(ctl.problem.blocks) == 7
    assert float(np.ptp(u[:, 0])) > 1e-3  # the inputs do change between blocks


def test_condensed_solves_stay_exact_along_a_flight() -> None:
    """Along a flight past ten obstacles, the condensed solve (rows judged on the predicted
    states, the previous working set one stage on) gives the QP's exact solution: every 15th
    step re-solved by Clarabel from the sparse form has the same objective, and every row of
    the full QP holds at the DAQP solution."""
    from tools.bench_solver import record

    sc, cfg, seq = record("attitude", 30, 10, 300, seed=0)
    ctl = SmpcController(replace(cfg, solver="daqp"), Mission(sc.mission, sc.vehicle.start_enu_m))
    assert isinstance(ctl.qp, CondensedQp)
    checked, checked_with_rows, rows_used = 0, 0, []
    n_rows = 0
    for i, (st, preds) in enumerate(seq):
        assert ctl.step(st.t, st, preds).diagnostics.ok
        rows_used.append(ctl.qp.rows_used)
        if i % 15:
            continue
        checked_with_rows += rows_used[-1] > 0
        sol = ctl.qp.last_solution
        assert sol is not None and sol.x is not None
        twin = _sparse_twin(ctl.qp)
        exact = twin.solve()
        assert exact.ok
        assert sol.objective == pytest.approx(exact.objective, rel=1e-5, abs=1e-4)
        ax = twin.A @ sol.x
        assert float(np.max(np.maximum(twin.l - ax, 0) + np.maximum(ax - twin.u, 0))) < 1e-5
        n_rows = twin.n_rows
        checked += 1
    assert checked == 20 and checked_with_rows >= 5  # obstacle and bound rows were in play...
    assert max(rows_used) < 0.1 * n_rows             # ...a few of them, never all


def test_risk_per_obstacle_spreads_the_budget_over_the_encounter() -> None:
    """risk = obstacle: an obstacle dead on the path is first tightened for the assumed
    boundary time; as the plan rides its boundary for longer the encounter's step count grows,
    so the row's back-off grows (its delta shrinks, never above delta); a budget of 1e-3
    backs off more than one of 0.1."""
    cfg = config_for(SHORT, {"risk.mode": "obstacle", "risk.delta": 0.5})
    mission = Mission(SHORT.mission, SHORT.vehicle.start_enu_m)
    mean, r_tot = np.array([6.0, 0.2]), 1.0 + cfg.obstacles.r_safe_m
    obs = ObstaclePrediction("o1", 1.0, np.tile(mean, (30, 1)), np.tile(0.25 * np.eye(2), (30, 1, 1)))
    final = {}
    for budget in (0.1, 1e-3):
        ctl = SmpcController(replace(cfg, risk=replace(cfg.risk, per_obstacle=budget)), mission)
        totals, back_off = [], []
        for i in range(60):
            st = VehicleState(0.02 * i, [0.05 * i, 0.0, 5.0], [2.5, 0.0, 0.0], [1, 0, 0, 0], armed=True)
            r = ctl.step(0.02 * i, st, [obs])
            assert r.diagnostics.ok and r.rows is not None
            totals.append(ctl.ledger.encounters["o1"].total)
            back_off.append(float(r.rows.offsets_m[0, 0] - r.rows.normals[0, 0] @ mean - r_tot))
        assert totals[0] >= cfg.risk.initial_boundary_s / cfg.mpc_dt_s and np.all(np.diff(totals) >= 0)
        assert totals[-1] > totals[0]                       # the plan showed a longer encounter than assumed
        assert np.all(np.diff(back_off) >= -1e-9) and back_off[-1] > back_off[0]
        final[budget] = back_off[-1]
    # sigma 0.5 m: the back-off is sigma Phi^-1(1 - delta); 1e-3 over ~20 steps needs about 2.9 sigma
    assert final[1e-3] > final[0.1] + 0.3 and final[1e-3] == pytest.approx(0.5 * 2.92, abs=0.15)


def test_risk_per_flight_spreads_the_budget_over_the_flights_boundary_steps() -> None:
    """risk = flight: with two obstacles on the path and one far off it, the budget is spread
    over the assumed encounters of the two (the far one does not count), so each boundary
    step gets budget / (2 x risk_flight_encounter_s / dt); as the plan rides the first
    obstacle's boundary for longer than assumed the allocation falls, never rises; the
    ledger's expected collision steps grow from zero and stay of the budget's order."""
    budget = 0.01
    cfg = config_for(SHORT, {"risk.mode": "flight", "risk.per_flight": 2 * budget, "risk.reserve": 0.5,
                             "risk.delta": 0.5, "risk.flight_encounter_s": 0.5})  # the plan's share: half of twice it
    mission = Mission(SHORT.mission, SHORT.vehicle.start_enu_m)
    cov = np.tile(0.25 * np.eye(2), (30, 1, 1))
    on_path = [ObstaclePrediction(f"o{i}", 1.0, np.tile([x, 0.2], (30, 1)), cov) for i, x in ((1, 6.0), (2, 20.0))]
    far = ObstaclePrediction("far", 1.0, np.tile([15.0, 15.0], (30, 1)), cov)
    ctl = SmpcController(cfg, mission)
    n_enc = cfg.risk.flight_encounter_s / cfg.mpc_dt_s
    alloc, spent = [], []
    for i in range(50):  # the vehicle's states given: it stays out of the obstacles
        st = VehicleState(0.02 * i, [0.05 * i, 0.0, 5.0], [2.5, 0.0, 0.0], [1, 0, 0, 0], armed=True)
        r = ctl.step(0.02 * i, st, [*on_path, far])
        assert r.diagnostics.ok
        alloc.append(r.diagnostics.step_risk)
        spent.append(r.diagnostics.risk_spent)
    assert alloc[0] == pytest.approx(budget / (2 * n_enc), rel=1e-9)
    assert "far" not in ctl.risk.met or ctl.risk.met["far"] == 0.0
    assert np.all(np.diff(alloc) <= 1e-15) and alloc[-1] < 0.6 * alloc[0]  # the encounter outgrew 0.5 s
    assert ctl.risk.met["o1"] > 2 * n_enc and ctl.risk.met["o2"] == n_enc
    steps = sum(ctl.risk.met.values())
    to_come = steps - sum(ctl.risk.flown.values())
    # the even share, or less where the ledger shows the flight ahead of it (spent[-2]: the
    # ledger before the last tick's spending, which the last allocation saw)
    assert alloc[-1] == pytest.approx(min(budget / steps, (budget - spent[-2]) / to_come), rel=1e-9)
    assert alloc[-1] <= budget / steps
    assert spent[0] >= 0.0 and np.all(np.diff(spent) >= 0.0) and 0.0 < spent[-1] < budget
    # a bigger budget backs off less
    loose = SmpcController(replace(cfg, risk=replace(cfg.risk, per_flight=1.0)), mission)
    st = VehicleState(0.0, [0.0, 0.0, 5.0], [2.5, 0.0, 0.0], [1, 0, 0, 0], armed=True)
    r_tight, r_loose = ctl.step(1.0, st, on_path), loose.step(0.0, st, on_path)
    assert r_tight.rows is not None and r_loose.rows is not None
    assert r_tight.rows.offsets_m[0, 0] > r_loose.rows.offsets_m[0, 0] + 0.3


def test_risk_per_flight_ledger_stays_bounded_under_a_flood_of_ids() -> None:
    """A flood of new obstacle ids (a hostile feed): the flight's ledger keeps at most a few
    hundred ids, folding the rest into sums, and the allocation only ever falls (every new id
    ahead is one more assumed encounter)."""
    cfg = config_for(SHORT, {"risk.mode": "flight", "risk.delta": 0.5})
    ctl = SmpcController(cfg, Mission(SHORT.mission, SHORT.vehicle.start_enu_m))
    cov = np.tile(0.25 * np.eye(2), (30, 1, 1))
    st = VehicleState(0.0, [0.0, 0.0, 5.0], [2.5, 0.0, 0.0], [1, 0, 0, 0], armed=True)
    alloc = []
    for i in range(40):
        preds = [ObstaclePrediction(f"x{i}-{j}", 0.5, np.tile([8.0 + 2.0 * j, 3.0], (30, 1)), cov) for j in range(10)]
        r = ctl.step(0.02 * i, st, preds)
        assert r.diagnostics.ok
        alloc.append(r.diagnostics.step_risk)
    assert len(ctl.risk.met) <= 256 + cfg.max_obstacles and ctl.risk.met_folded > 0.0
    assert np.all(np.diff(alloc) <= 1e-18) and alloc[-1] > 0.0


@pytest.mark.parametrize("obstacle_y", [26.0, 27.5])
def test_converged_linearization_rides_the_nonlinear_distance_constraint(obstacle_y: float) -> None:
    """linearization = converged (sequential convex programming) with covariance 0 is the
    deterministic controller with the nonlinear distance constraint: its plan touches the
    obstacle's circle (r + r_safe) from outside, where one half-space at the current position
    keeps a margin, and it gets further along the path."""
    sc = load_scenario(ROOT / "scenarios/env1.toml")
    out = {}
    for lin in ("current", "converged"):
        cfg = config_for(sc, {"obstacles.linearization": lin, "risk.mode": "stage",
                              "obstacles.covariance_source": "fixed",
                              "obstacles.fixed_covariance_m2": [[0.0, 0.0], [0.0, 0.0]]})
        ctl = SmpcController(cfg, Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m)))
        c = np.array([-38.0, obstacle_y])
        ob = ObstaclePrediction("o", 3.0, np.tile(c, (cfg.horizon, 1)), np.zeros((cfg.horizon, 2, 2)))
        st = VehicleState(0.0, [-45.0, 25.0, 10.0], [3.0, 0.0, 0.0], [1, 0, 0, 0], armed=True, landed=False)
        r = ctl.step(0.0, st, [ob])
        assert r.diagnostics.ok
        p = r.plan.positions_enu_m[1:, :2]
        out[lin] = (float(np.min(np.hypot(*(p - c).T)) - 3.0 - cfg.obstacles.r_safe_m), float(p[-1, 0]))
    (gap_cur, x_cur), (gap_scp, x_scp) = out["current"], out["converged"]
    assert -0.01 <= gap_scp <= 0.02 and gap_cur > 0.05 and x_scp > x_cur + 0.5, out


def _speed_qp(backend: object, sides: int) -> QpForm:
    """The attitude model at rest, asked to fly 7 m/s at 45 deg (4.95 m/s per axis: inside the
    6 m/s box) from the start, the horizontal speed polygon on or off."""
    pr = SmpcProblem(PredictionModel("attitude", QuadParams()), 30, 0.1, 2, QpWeights(),
                     QpBounds(speed_polygon_sides=sides), hover_thrust_normalized=0.5)
    qp = make_qp(pr, backend)  # type: ignore[arg-type]
    lay, b = pr.layout, pr.bounds
    vb = b.max_vel_m_s
    hi = lay.soft_columns(position=BIG, velocity=(vb[0], vb[0], vb[1]), tilt=b.max_tilt_rad)
    qp.set_soft_bounds(np.tile(-hi, (30, 1)), np.tile(hi, (30, 1)))
    v_ref = np.array([4.95, 4.95, 0.0])
    z_ref = np.zeros((31, pr.nz))
    z_ref[:, lay.states.pos] = np.outer(0.1 * np.arange(31), v_ref)
    z_ref[:, lay.states.vel] = v_ref
    qp.set_reference(z_ref, np.zeros((30, pr.nu)))
    qp.set_affine(np.zeros((30, pr.nz)))
    qp.set_yaw(0.3)   # the polygon is in the QP's (yaw) frame, like the box
    qp.set_initial(np.zeros(pr.nz))
    return qp


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_speed_polygon_bounds_the_horizontal_speed_as_a_norm(solver: str) -> None:
    """The per-axis box lets a diagonal plan reach sqrt(2) x 6 m/s; with the 8-sided polygon
    (vertices on the circle of 6 m/s, one at 45 deg) the plan's horizontal speed stays at
    most 6 m/s, and the condensed and sparse forms find the same optimum."""
    def make() -> object:
        return (DaqpBackend(primal_tol=1e-9) if solver == "daqp"
                else OsqpBackend(eps_abs=1e-8, eps_rel=1e-8, max_iter=200000, polish=True))
    speeds = {}
    for sides in (0, 8):
        qp = _speed_qp(make(), sides)
        sol = qp.solve()
        assert sol.ok and sol.x is not None, sol.status
        vel = qp.states(sol.x)[1:, qp.problem.layout.states.vel]
        speeds[sides] = float(np.max(np.hypot(vel[:, 0], vel[:, 1])))
        twin = _sparse_twin(qp)
        ref = twin.solve()
        assert ref.ok
        assert sol.objective == pytest.approx(ref.objective, rel=1e-4, abs=1e-3)
    assert speeds[0] > 6.5           # the box alone: the reference's 7 m/s, nearly
    assert speeds[8] <= 6.0 + 1e-3   # the polygon: its vertex at 45 deg is 6 m/s
    assert speeds[8] > 5.9           # and the plan uses it


def test_speed_polygon_sides_are_checked() -> None:
    from smpc_offboard.contracts.tomlconf import ConfigError
    from smpc_offboard.core.qp.problem import speed_rows

    with pytest.raises(ConfigError, match="speed_polygon_sides"):
        QpBounds(speed_polygon_sides=3)
    normals, h = speed_rows(QpBounds(speed_polygon_sides=8))
    assert normals.shape == (8, 2)
    assert h == pytest.approx(6.0 * np.cos(np.pi / 8))
    assert speed_rows(QpBounds())[0].shape == (0, 2)


def _inside_step(recovery: float) -> SmpcController:
    """env1's controller, the vehicle 6.4 m from a static obstacle's centre (radius 5,
    covariance I: inside its tightened boundary), flying at it at 1 m/s."""
    sc = load_scenario(ROOT / "scenarios/env1.toml")
    cfg = config_for(sc, {"risk.mode": "stage", "risk.delta": 0.05, "obstacles.recovery_acc_m_s2": recovery,
                          "reference.slow_within_s": 0.0})  # the rows alone, the reference at its speed
    ctl = SmpcController(cfg, Mission(sc.mission, sc.vehicle.start_enu_m))
    st = VehicleState(0.0, [-26.4, 25.0, 10.0], [1.0, 0.0, 0.0], [1, 0, 0, 0], armed=True)
    preds = [ObstaclePrediction("o", 5.0, np.tile([-20.0, 25.0], (30, 1)), np.tile(np.eye(2), (30, 1, 1)))]
    ctl.step(0.0, st, preds)
    ctl.step(0.02, st, preds)
    return ctl


def test_recovery_ramp_replaces_a_row_the_vehicle_is_past() -> None:
    """Known answer: a row the vehicle violates now becomes min(b, v_n t + a t^2 / 2) relative
    to it (v_n its velocity along the normal, a = recovery_acc_m_s2); the rows it keeps are
    unchanged. The ramp is nearly one the plan can fly (slack: centimetres), and the plan
    leaves the tightened region, where without it the one slack lets every stage stay as deep
    as the first must (2 m here)."""
    off, on = _inside_step(0.0), _inside_step(2.0)
    b0, b1 = off.qp.obstacle_b[0], on.qp.obstacle_b[0]
    a = on.qp.obstacle_a[0]
    assert (b0 > 0).sum() >= 10            # the vehicle is past most of the horizon's rows
    t = 0.1 * np.arange(1, 31)
    ramp = (a @ np.array([1.0, 0.0])) * t + 0.5 * 2.0 * t * t
    np.testing.assert_allclose(b1, np.where(b0 > 0, np.minimum(b0, ramp), b0), atol=1e-12)
    sol_off, sol_on = off.qp.solve(), on.qp.solve()
    assert sol_off.ok and sol_on.ok
    slack_on, slack_off = float(on.qp.obstacle_slacks(sol_on.x)[0]), float(off.qp.obstacle_slacks(sol_off.x)[0])
    assert slack_on < 0.05
    assert slack_off > 0.3
    pos = on.qp.states(sol_on.x)[1:, on.model.states.pos][:, :2]
    margin = np.sum(a * pos, axis=1) - b0
    assert margin[0] < -1.5 and margin[19] > 0.0   # out of the tightened region within 2 s
    pos_off = off.qp.states(sol_off.x)[1:, off.model.states.pos][:, :2]
    assert float(np.sum(a[-1] * pos_off[-1]) - b0[-1]) < -1.5   # without: still inside at 3 s


def _gap_rows(gap_width_m: float) -> np.ndarray:
    """Back-offs (n, N) of the flight budget's rows for environment 2's first two obstacles
    (radius 5, covariance I, 8.8 m between their edges), the vehicle at the start."""
    sc = load_scenario(ROOT / "scenarios/env2.toml")
    cfg = config_for(sc, {"risk.mode": "flight", "risk.delta": 0.5, "risk.gap_width_m": gap_width_m})
    ctl = SmpcController(cfg, Mission(sc.mission, sc.vehicle.start_enu_m))
    p0 = np.array([-40.0, 25.0, 10.0])
    st = VehicleState(0.0, p0, [1.0, 0.0, 0.0], [1, 0, 0, 0], armed=True)
    centres = {"o1": (-25.0, 21.0), "o2": (-8.0, 29.0)}
    preds = [ObstaclePrediction(k, 5.0, np.tile(c, (30, 1)), np.tile(np.eye(2), (30, 1, 1)))
             for k, c in centres.items()]
    ctl.step(0.0, st, preds)
    qp = ctl.qp
    n = int(qp.obstacle_active.sum())
    a, b = qp.obstacle_a[:n], qp.obstacle_b[:n] + qp.obstacle_a[:n] @ p0[:2]
    mu = np.array([centres[k] for k in qp.obstacle_keys[:n]])
    return b - np.einsum("knj,kj->kn", a, mu) - (5.0 + cfg.obstacles.r_safe_m)


def test_gap_floor_keeps_a_strip_between_two_obstacles() -> None:
    """Known answer: 18.8 m between the centres, 8.8 m between the edges; with r_safe 0.5 and a
    2 m strip each may back off (8.8 - 1 - 2) / 2 = 2.9 m (sigma 1 along every normal), where
    the flight budget's even share alone backs off more and closes the gap."""
    even, floored = _gap_rows(0.0), _gap_rows(2.0)
    gap = np.hypot(17.0, 8.0) - 10.0
    room = 0.5 * (gap - 1.0 - 2.0)
    assert room == pytest.approx(2.9, abs=0.01)
    assert float(even.min()) > room + 0.3
    np.testing.assert_allclose(floored, room, atol=1e-6)


def test_cross_track_clamp_known_answers() -> None:
    """Each stage's reference is brought to within the limit across its direction of travel
    from the vehicle; along the path, in altitude and at rest it is kept."""
    from smpc_offboard.core.missions import clamp_cross_track as _clamp_cross_track

    rel = np.array([[3.0, 9.0, 1.0], [6.0, -0.5, 0.0], [0.0, 9.0, 0.0], [4.0, 3.0, 0.0]])
    vel = np.array([[3.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    out = _clamp_cross_track(rel, vel, 1.0)
    assert np.allclose(out, [[3.0, 1.0, 1.0], [6.0, -0.5, 0.0], [0.0, 9.0, 0.0], [1.0, 3.0, 0.0]])
    assert np.array_equal(_clamp_cross_track(rel, np.zeros_like(vel), 1.0), rel)


def _return_from_offset(cross_track_m: float, seconds: float = 10.0) -> tuple[float, float, float]:
    """A point mass (the setpoint's tilt gives the acceleration) started 9 m beside env1's path
    at its speed, no obstacle: (max lateral speed, max speed, last time more than 0.5 m off)."""
    sc = load_scenario(ROOT / "scenarios/env1.toml")
    cfg = config_for(sc, {"reference.cross_track_max_m": cross_track_m})
    ctl = SmpcController(cfg, Mission(sc.mission, np.array([-45.0, 25.0, 10.0])))
    pos, vel = np.array([-45.0, 16.0, 10.0]), np.array([3.0, 0.0, 0.0])
    drag = cfg.params.drag_coefficient / cfg.params.mass_kg
    dt, v_lat, v_max, off_t = 0.02, 0.0, 0.0, 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        r = ctl.step(t, VehicleState(t, pos, vel, [1, 0, 0, 0], armed=True, landed=False), [])
        phi, theta, psi = euler_zxy_from_quat(r.setpoint.q_enu_flu)
        c, s = np.cos(psi), np.sin(psi)
        acc = 9.80665 * np.array([s * phi + c * theta, s * theta - c * phi, 0.0]) - drag * vel
        vel = vel + acc * dt
        vel[2] = 0.0
        pos = pos + vel * dt
        v_lat, v_max = max(v_lat, abs(float(vel[1]))), max(v_max, float(np.hypot(vel[0], vel[1])))
        off_t = t if abs(pos[1] - 25.0) > 0.5 else off_t
    return v_lat, v_max, off_t


def test_the_cross_track_clamp_brings_a_detour_back_without_a_sprint() -> None:
    """Without the clamp the whole 9 m pulls: the plan sprints back at the speed bound (6 m/s
    across, 6.7 in all). With the default 1 m it comes back at about 1.1 m/s, on the path
    within 9 s, never faster than the mission's 3 m/s and a little."""
    v_lat, v_max, off_t = _return_from_offset(1.0)
    assert 0.8 < v_lat < 1.4 and v_max < 3.5 and off_t < 9.0, (v_lat, v_max, off_t)
    v_lat0, v_max0, off_t0 = _return_from_offset(0.0)
    assert v_lat0 > 5.0 and v_max0 > 6.0 and off_t0 < 3.5, (v_lat0, v_max0, off_t0)

