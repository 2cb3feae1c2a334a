"""Commands an airframe can follow (issue 10): the tilt polygon, the thrust cap and the rate
rows of the QP, the shaping every setpoint goes through, and flights that keep them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.contracts.types import VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.model import GRAVITY_M_S2
from smpc_offboard.core.qp import QpBounds, QpSolution, command_rows, tilt_polygon_normals
from tools.sim import SimOptions, fly

ROOT = Path(__file__).resolve().parents[1]
ENV1 = load_scenario(ROOT / "scenarios/env1.toml")
SHORT = load_scenario(ROOT / "scenarios/short.toml")


def _thrust_normalized(phi: float, theta: float, a_z: float, hover: float) -> float:
    return hover * (GRAVITY_M_S2 + a_z) / (GRAVITY_M_S2 * math.cos(phi) * math.cos(theta))


def test_tilt_polygon_has_its_vertices_on_the_axes() -> None:
    b = QpBounds()
    g, h = command_rows(b, 0.5, (1,), 0.1)
    tilt_rows = g[0::2, :2]
    for v in ([b.max_tilt_rad, 0.0], [0.0, -b.max_tilt_rad]):
        assert np.max(tilt_rows @ v - h[0::2]) == pytest.approx(0.0, abs=1e-12)  # a vertex: on the boundary
    n = tilt_polygon_normals(8)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


def test_command_rows_bound_the_true_tilt_and_thrust() -> None:
    """Every (phi, theta, a_z) the rows admit has a true tilt (cos = cos phi cos theta) and a
    normalized thrust within their bounds: feasible by construction, checked on 20,000 points."""
    rng = np.random.default_rng(11)
    for hover in (0.35, 0.5, 0.62):
        b = QpBounds()
        g, h = command_rows(b, hover, (1,), 0.1)
        pts = np.column_stack([rng.uniform(-0.8, 0.8, 20000), rng.uniform(-0.8, 0.8, 20000),
                               rng.uniform(-7.0, 7.0, 20000)])
        ok = np.all(pts @ g.T <= h + 1e-12, axis=1)
        assert ok.sum() > 2000
        for phi, theta, a_z in pts[ok]:
            assert math.acos(math.cos(phi) * math.cos(theta)) <= b.max_tilt_rad + 1e-9
            assert _thrust_normalized(phi, theta, a_z, hover) <= b.max_thrust_normalized + 1e-9
        # and the admitted set is not much smaller than the true one at level flight
        level_cap = b.max_thrust_normalized * GRAVITY_M_S2 / hover - GRAVITY_M_S2
        assert np.all(np.array([0.0, 0.0, level_cap]) @ g.T <= h + 1e-9)


def test_rate_rows_between_blocks() -> None:
    b = QpBounds()
    g, h = command_rows(b, 0.5, (1, 2), 0.1)
    v = np.zeros(6)
    v[3] = b.max_tilt_rate_rad_s * 0.15          # roll changes over 1.5 stages: exactly the rate
    assert np.max(g @ v - h) == pytest.approx(0.0, abs=1e-12)
    v[3] *= 1.01
    assert np.max(g @ v - h) > 0


def _state(t: float, pos: list[float], vel: list[float], q: list[float] | None = None) -> VehicleState:
    return VehicleState(t, pos, vel, q or [1.0, 0.0, 0.0, 0.0], armed=True, mode="OFFBOARD", landed=False)


def test_fallbacks_are_shaped_too() -> None:
    """A solver failure's braking command from fast flight: the tilt setpoint still turns at
    most its rate per tick, and never leaves the polygon or the thrust cap."""
    cfg = ControllerConfig(max_failures=1)
    sc = SHORT
    ctl = SmpcController(cfg, Mission(sc.mission, [0.0, 0.0, 5.0]))
    prev = None
    for i in range(60):
        t = 0.02 * i
        res = ctl.step(t, _state(t, [5.0 + 0.1 * i, 0.0, 5.0], [6.0, 0.0, 0.0]))
        if i == 20:   # from here the solver "fails": the next steps are the fallback's
            ctl.qp.solve = lambda *a, **k: QpSolution(  # type: ignore[method-assign]
                None, False, "forced failure", 0, 0.0, float("nan"))
        sp = res.setpoint
        z = frames.body_z_enu(sp.q_enu_flu)
        assert math.degrees(math.acos(min(1.0, z[2]))) <= math.degrees(cfg.bounds.max_tilt_rad) + 1e-6
        assert sp.thrust_normalized <= cfg.bounds.max_thrust_normalized + 1e-12
        assert np.all(np.isfinite(sp.q_enu_flu))
        if prev is not None:
            turn = math.degrees(math.acos(min(1.0, float(z @ prev))))
            assert turn <= math.degrees(math.sqrt(2) * cfg.bounds.max_tilt_rate_rad_s * 0.02) + 0.05
        prev = z
        if i > 21:
            assert res.diagnostics.fallback == "brake"


def test_env1_commands_are_smooth_and_within_bounds() -> None:
    """Issue 10's targets at 50 Hz on environment 1, in the in-process simulator (the mock's
    plant and autopilot, the tracker, the controller): tilt-setpoint turn <= 4 deg per tick in
    99 % of ticks and never > 10, combined tilt never above its bound, thrust <= 0.8 in 99 %."""
    fl = fly(ENV1, None, SimOptions(seed=3))
    s = fl.command_stats()
    assert fl.score.goal_reached and fl.goal_time_s is not None and fl.goal_time_s < 45.0
    assert s["turn_deg_p99"] <= 4.0 and s["turn_deg_max"] <= 10.0
    assert s["tilt_deg_max"] <= 35.0 + 1e-6
    assert s["thrust_p99"] <= 0.8 + 1e-9


def test_heavy_airframe_with_a_slow_attitude_loop_reaches_the_goal() -> None:
    """Thrust-to-weight 1.6 (a payload) and an attitude loop twice as slow: the goal, and no
    more than 1 m of height lost once at cruise altitude."""
    fl = fly(ENV1, None, SimOptions(seed=2, thrust_to_weight=1.6, attitude_loop_slowdown=2.0))
    assert fl.score.goal_reached
    assert fl.height_lost_m() <= 1.0
    assert fl.score.max_speed_m_s < 8.0
