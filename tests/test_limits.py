"""Hard limits on the command (limits.py): known answers, and in closed loop an obstacle
that would push the QP's slacks past the speed and the box leaves the vehicle braking."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.app.config import controller_for_scenario
from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehicleState
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.control.limits import HardLimits, allowed_velocity, limit_acceleration
from smpc_offboard.core.frames import euler_zxy_from_quat
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.model import GRAVITY_M_S2

ROOT = Path(__file__).resolve().parents[1]
LIM = HardLimits(speed_margin=1.0, box_margin_m=1.0, brake_acc_m_s2=2.0, lookahead_s=0.5)
LO, HI, VMAX = np.array([0.0, 0.0, 0.0]), np.array([100.0, 50.0, 20.0]), np.array([6.0, 6.0, 3.0])


def test_allowed_velocity_known_answers() -> None:
    # 9 m before the +x face (box + 1 m margin): sqrt(2 * 2 * 9) = 6 m/s; 1 m: 2 m/s
    lo, hi = allowed_velocity(np.array([91.0, 25.0, 10.0]), VMAX, LO, HI, LIM)
    assert hi[0] == pytest.approx(6.0) and hi[1] == pytest.approx(6.0) and hi[2] == pytest.approx(3.0)
    _, hi = allowed_velocity(np.array([100.0, 25.0, 10.0]), VMAX, LO, HI, LIM)
    assert hi[0] == pytest.approx(2.0)
    _, hi = allowed_velocity(np.array([104.0, 25.0, 10.0]), VMAX, LO, HI, LIM)   # outside: back only
    assert hi[0] == 0.0 and lo[0] == pytest.approx(-6.0)


def test_limit_acceleration_brakes_what_is_over_and_leaves_the_rest() -> None:
    pos = np.array([50.0, 25.0, 10.0])
    dt = 0.02
    acc, why = limit_acceleration(np.array([1.0, 0.5, 0.0]), pos, np.array([3.0, 0.0, 0.0]), VMAX, LO, HI, LIM, dt)
    assert why == "" and np.array_equal(acc, [1.0, 0.5, 0.0])
    # 5.99 m/s and 2 m/s^2 more: it would pass 6 within the step -> (6 - 5.99) / 0.5 = 0.02 m/s^2
    acc, why = limit_acceleration(np.array([2.0, 0.0, 0.0]), pos, np.array([5.99, 0.0, 0.0]), VMAX, LO, HI, LIM, dt)
    assert why == "speed" and acc[0] == pytest.approx(0.02)
    # 9 m/s along x with 2 m/s^2 more asked: (6 - 9) / 0.5 = -6 m/s^2; y untouched
    acc, why = limit_acceleration(np.array([2.0, 0.5, 0.0]), pos, np.array([9.0, 0.0, 0.0]), VMAX, LO, HI, LIM, dt)
    assert why == "speed" and acc[0] == pytest.approx(-6.0) and acc[1] == 0.5
    # braking harder than that already: left as it is
    acc, why = limit_acceleration(np.array([-8.0, 0.0, 0.0]), pos, np.array([9.0, 0.0, 0.0]), VMAX, LO, HI, LIM, dt)
    assert acc[0] == -8.0
    # 1 m from the face at 5 m/s: allowed 2 m/s -> (2 - 5) / 0.5 = -6 m/s^2
    acc, why = limit_acceleration(np.zeros(3), np.array([100.0, 25.0, 10.0]), np.array([5.0, 0.0, 0.0]),
                                  VMAX, LO, HI, LIM, dt)
    assert why == "box" and acc[0] == pytest.approx(-6.0)


def test_the_horizontal_hard_speed_is_a_norm() -> None:
    """PX4's MPC_XY_VEL_MAX bounds |v_xy|: diagonally at 4.5 m/s per axis (6.36 m/s) with more
    asked along the velocity, the along part is clipped to (6 - 6.364) / 0.5 = -0.728 m/s^2 and
    the part across it (a turn) kept; per axis (the old form) nothing is over."""
    pos, dt = np.array([50.0, 25.0, 10.0]), 0.02
    vel = np.array([4.5, 4.5, 0.0])
    u = vel[:2] / np.hypot(4.5, 4.5)
    across = np.array([-u[1], u[0]])
    asked = np.zeros(3)
    asked[:2] = 1.0 * u + 0.7 * across
    acc, why = limit_acceleration(asked, pos, vel, VMAX, LO, HI, LIM, dt)
    assert why == "speed"
    assert float(acc[:2] @ u) == pytest.approx((6.0 - np.hypot(4.5, 4.5)) / 0.5)
    assert float(acc[:2] @ across) == pytest.approx(0.7) and acc[2] == 0.0
    acc, why = limit_acceleration(asked, pos, vel, VMAX, LO, HI, replace(LIM, horizontal_speed="axis"), dt)
    assert why == "" and np.array_equal(acc, asked)
    # under the norm, nothing is touched; braking harder than asked is left as it is
    acc, why = limit_acceleration(asked, pos, np.array([4.0, 4.0, 0.0]), VMAX, LO, HI, LIM, dt)
    assert why == "" and np.array_equal(acc, asked)
    brake = np.array([-3.0 * u[0], -3.0 * u[1], 0.0])
    acc, why = limit_acceleration(brake, pos, vel, VMAX, LO, HI, LIM, dt)
    assert why == "" and np.array_equal(acc, brake)


def _fly(hostile: ObstaclePrediction | None, enabled: bool, seconds: float = 25.0) -> tuple[float, float, int]:
    """A point-mass plant (the setpoint's tilt gives the acceleration, altitude held) under
    the env1 controller: (max speed m/s, farthest outside the box m, ticks hard-limited)."""
    sc = load_scenario(ROOT / "scenarios/env1.toml")
    cfg = controller_for_scenario(sc)
    cfg = replace(cfg, hard_limits=replace(cfg.hard_limits, enabled=enabled))
    ctl = SmpcController(cfg, Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m)))
    pos = np.array([sc.vehicle.start_enu_m[0] + 5.0, sc.vehicle.start_enu_m[1], 10.0])
    vel = np.zeros(3)
    drag = cfg.params.drag_coefficient / cfg.params.mass_kg
    lo, hi = np.asarray(cfg.bounds_min_enu_m), np.asarray(cfg.bounds_max_enu_m)
    vmax = out = 0.0
    limited = 0
    dt = 0.02
    for k in range(int(seconds / dt)):
        t = k * dt
        st = VehicleState(t, pos, vel, [1, 0, 0, 0], armed=True, landed=False)
        r = ctl.step(t, st, [] if hostile is None else [hostile])
        limited += bool(r.diagnostics.hard_limit)
        phi, theta, psi = euler_zxy_from_quat(r.setpoint.q_enu_flu)
        c, s = np.cos(psi), np.sin(psi)
        acc = GRAVITY_M_S2 * np.array([s * phi + c * theta, s * theta - c * phi, 0.0]) - drag * vel
        vel = vel + acc * dt
        vel[2] = 0.0
        pos = pos + vel * dt
        vmax = max(vmax, float(np.hypot(vel[0], vel[1])))
        out = max(out, float(np.max(np.maximum(lo[:2] - pos[:2], pos[:2] - hi[:2]))))
    return vmax, out, limited


def test_an_obstacle_that_demands_a_sprint_leaves_the_vehicle_braking() -> None:
    """Issue 13's radius-10^6 detection, as a prediction (the feed's plausibility refuses it;
    this is the layer behind): its half-spaces push the plan out of the box at any speed.
    Without the hard limits the vehicle sprints (14 m/s) and leaves the box by 55 m; with them
    it stays near 1.1 x 6 = 6.6 m/s horizontally (the norm; 7.1 measured, the tilt's rate limit
    lets it overshoot; per axis it was 9.1) and within 2.5 m of the box (its 1 m margin and the
    tilt-rate-limited braking)."""
    n = 30
    hostile = ObstaclePrediction("big", 1e6, np.tile([-40.0, 25.5], (n, 1)), np.tile(0.1 * np.eye(2), (n, 1, 1)))
    vmax, out, limited = _fly(hostile, enabled=True)
    assert vmax <= 7.5 and out <= 2.5 and limited > 0, (vmax, out, limited)
    vmax_free, out_free, _ = _fly(hostile, enabled=False)
    assert out_free > 20.0 and vmax_free > 10.0, (vmax_free, out_free)


def test_a_normal_flight_is_untouched_by_the_hard_limits() -> None:
    """No obstacle: the QP's own bounds keep it inside; the hard limits never act."""
    vmax, out, limited = _fly(None, enabled=True)
    assert limited == 0 and vmax <= 6.6 and out <= 0.0, (vmax, out, limited)


def _limit_in_arrays(acc: np.ndarray, pos: np.ndarray, vel: np.ndarray, v_max: np.ndarray, lo: np.ndarray,
                     hi: np.ndarray, lim: HardLimits, dt_s: float) -> tuple[np.ndarray, str]:
    """limit_acceleration as it was written in numpy arrays throughout (the scalar check must
    give the same bits and the same reason)."""
    t = lim.lookahead_s
    norm_hit = False
    if lim.horizontal_speed == "norm":
        v_next = vel[:2] + acc[:2] * dt_s
        speed = float(np.hypot(vel[0], vel[1]))
        if float(np.hypot(v_next[0], v_next[1])) > v_max[0]:
            u = vel[:2] / speed if speed > 1e-9 else v_next / float(np.hypot(v_next[0], v_next[1]))
            along = float(acc[:2] @ u)
            allowed = min(along, (float(v_max[0]) - speed) / t)
            if allowed != along:
                acc = acc.copy()
                acc[:2] += (allowed - along) * u
                norm_hit = True
    d_hi = np.maximum(hi + lim.box_margin_m - pos, 0.0)
    d_lo = np.maximum(pos - (lo - lim.box_margin_m), 0.0)
    v_hi = np.minimum(v_max, np.sqrt(2.0 * lim.brake_acc_m_s2 * d_hi))
    v_lo = -np.minimum(v_max, np.sqrt(2.0 * lim.brake_acc_m_s2 * d_lo))
    v_next3 = vel + acc * dt_s
    over_hi, over_lo = v_next3 > v_hi, v_next3 < v_lo
    if not (over_hi.any() or over_lo.any()):
        return acc, "speed" if norm_hit else ""
    out = acc.copy()
    out[over_hi] = np.minimum(acc[over_hi], (v_hi[over_hi] - vel[over_hi]) / t)
    out[over_lo] = np.maximum(acc[over_lo], (v_lo[over_lo] - vel[over_lo]) / t)
    box = (over_hi & (v_hi < v_max)) | (over_lo & (v_lo > -v_max))
    return out, "box" if box.any() else "speed"


def test_the_limits_agree_with_a_plain_array_form() -> None:
    """On 20,000 seeded draws, inside, at and past the speed and the box, with both
    horizontal-speed kinds, limit_acceleration gives the output and reason of the plain array
    form written out here."""
    rng = np.random.default_rng(7)
    seen: set[str] = set()
    for i in range(20000):
        lim = LIM if i % 2 else HardLimits(speed_margin=1.0, horizontal_speed="axis", lookahead_s=0.5)
        pos = rng.uniform([-5.0, -5.0, -5.0], [105.0, 55.0, 25.0])
        vel = rng.normal(0.0, 4.0, 3)
        acc = rng.normal(0.0, 5.0, 3)
        dt = float(rng.choice([0.001, 0.02, 0.1]))
        got, why = limit_acceleration(acc, pos, vel, VMAX, LO, HI, lim, dt)
        want, why_want = _limit_in_arrays(acc, pos, vel, VMAX, LO, HI, lim, dt)
        assert why == why_want and np.allclose(got, want, rtol=1e-12, atol=1e-12), (i, got, want, why, why_want)
        np.testing.assert_allclose(allowed_velocity(pos, VMAX, LO, HI, lim)[1],
                                   np.minimum(VMAX, np.sqrt(2.0 * lim.brake_acc_m_s2
                                                            * np.maximum(HI + lim.box_margin_m - pos, 0.0))),
                                   rtol=1e-12)
        seen.add(why)
    assert seen == {"", "speed", "box"}, seen
