"""The core's fused kernels against their specification, the plain numpy forms (core.chance,
core.missions), within rounding; and nothing compiles after the warm-up."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import MissionSpec, load_scenario
from smpc_offboard.core import chance
from smpc_offboard.core.control import reference_kernel, rows_kernel
from smpc_offboard.core.missions import Mission, clamp_cross_track

ROOT = Path(__file__).resolve().parents[1]
RTOL = 1e-12


def _case(rng: np.random.Generator) -> dict[str, np.ndarray | float]:
    p, n = int(rng.integers(1, 12)), 30
    lin = np.cumsum(rng.normal(0.3, 0.2, (n, 2)), axis=0)
    mu = lin[None] + rng.normal(0.0, 6.0, (p, 1, 2)) + np.cumsum(rng.normal(0.0, 0.1, (p, n, 2)), axis=1)
    if p > 2:
        mu[0] = lin                                      # a mean on the linearization point: the degenerate normal
    m = rng.normal(size=(p, n, 2, 2)) * 0.4
    sig = m @ np.swapaxes(m, -1, -2)
    d = rng.normal(size=2)
    return {"lin": lin, "mu": mu, "sig": sig, "radii": rng.uniform(0.5, 4.0, p), "p0": lin[0] + rng.normal(0, 1, 2),
            "d": d / np.hypot(*d), "prev": rng.choice([-1.0, 0.0, 1.0], p)}


@pytest.mark.parametrize("seed", range(200))
def test_row_geometry_and_offsets_are_chances(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c = _case(rng)
    lin, mu, sig, radii, p0, d, prev = (c[k] for k in ("lin", "mu", "sig", "radii", "p0", "d", "prev"))
    max_obs, hyst, angle = int(rng.integers(1, 10)), 1.0, np.radians(35.0)
    sel, sides, a, spread, sigma_obs = rows_kernel.geometry(lin, mu, sig, radii, max_obs, p0, d[0], d[1], prev, hyst,
                                                            angle)
    # the specification
    off, dist, clearance = chance.clearances(lin, mu, radii)
    want_sel = np.argsort(clearance, kind="stable")[:max_obs]
    np.testing.assert_array_equal(sel, want_sel)
    want_sides = chance.choose_sides(p0[None] - mu[sel, 0], np.array([-d[1], d[0]]), prev[sel], hyst)
    np.testing.assert_array_equal(sides, want_sides)
    want_a = chance.steer_dead_ahead(chance.unit_normals(off[sel], dist[sel]), lin, mu[sel], d, want_sides, angle)
    np.testing.assert_allclose(a, want_a, rtol=RTOL, atol=1e-14)
    want_spread = np.maximum(chance.normal_spread(want_a, sig[sel]), 1e-12)
    np.testing.assert_allclose(spread, want_spread, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(sigma_obs, np.sqrt(np.median(want_spread, axis=1)), rtol=1e-10)
    z = rng.uniform(0.0, 3.0, len(sel))
    vel, t = rng.normal(0, 2, 2), 0.1 * np.arange(1, 31)
    rec = float(rng.choice([0.0, 2.0]))
    b_rel, b_world, base = rows_kernel.offsets(a, mu[sel], radii[sel], 0.5, z, spread, p0, vel, t, rec)
    want_b, want_base = chance.half_space_offsets(want_a, mu[sel], radii[sel], 0.5, z, want_spread)
    want_rel = chance.relative_offsets(want_a, want_b, p0, vel, t, rec)
    np.testing.assert_allclose(b_rel, want_rel, rtol=RTOL, atol=1e-10)
    np.testing.assert_allclose(b_world, want_rel + want_a @ p0, rtol=RTOL, atol=1e-10)
    np.testing.assert_allclose(base, want_base, rtol=RTOL, atol=1e-10)
    plan = lin + rng.normal(0, 0.5, lin.shape) - p0
    resid, boundary, held = rows_kernel.plan_rows(a, b_rel, np.ascontiguousarray(plan), 10)
    w_resid, w_boundary, w_held = chance.plan_on_rows(a, b_rel, plan, 10)
    np.testing.assert_allclose(resid, w_resid, rtol=RTOL, atol=1e-10)
    assert np.array_equal(boundary, w_boundary) and held == w_held
    np.testing.assert_allclose(rows_kernel.nearest_distance(np.ascontiguousarray(mu[:, 0]), lin),
                               chance.nearest_distance(mu[:, 0], lin), rtol=RTOL)
    if len(radii) > 1:
        np.testing.assert_allclose(rows_kernel.gap_room(np.ascontiguousarray(mu[:, 0]), radii, sel, 0.5, 2.0),
                                   chance.gap_room(mu[:, 0], radii, sel, 0.5, 2.0), rtol=RTOL, atol=1e-12)


def _missions() -> list[Mission]:
    env1 = load_scenario(ROOT / "scenarios/env1.toml")
    corner = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (12.0, 0.0, 10.0), (12.0, 9.0, 12.0),
                                                             (2.0, 14.0, 12.0)), speed_m_s=3.0)
    return [Mission(env1.mission, env1.vehicle.start_enu_m), Mission(corner, (-3.0, 1.0, 0.0))]


@pytest.mark.parametrize("mission", _missions(), ids=["env1", "corners"])
def test_the_stage_reference_is_the_missions(mission: Mission) -> None:
    rng = np.random.default_rng(11)
    stage_t = 0.1 * np.arange(31)
    for trial in range(300):
        progress = float(rng.uniform(-1.0, mission.duration_s + 2.0))
        have = trial % 7 != 0
        i = int(rng.integers(0, len(mission.points)))
        p0 = mission.points[i] + rng.normal(0.0, 3.0, 3)
        dt, scale = float(rng.choice([0.0, 0.02, 0.1])), float(rng.choice([1.0, 0.6, 0.0]))
        lead, clamp_m = 1.0, float(rng.choice([0.0, 1.0]))
        hint = progress if have else 0.0
        lo, hi = mission.projection_window(hint)
        tau, pos, vel, acc, rel = reference_kernel.stage_reference(
            p0, hint, have, lo, hi, dt, scale, lead, mission.times, mission.points, mission.seg_dt, mission.seg_d,
            mission.seg_vel, mission.seg_dd, stage_t, clamp_m)
        # the specification: Mission.project, the advance, Mission.sample, clamp_cross_track
        projected = mission.project(p0, hint)
        want_tau = progress + dt * scale if have else projected
        want_tau = min(max(want_tau, projected - lead), projected + max(lead * scale, 0.05))
        assert tau == pytest.approx(want_tau, rel=RTOL, abs=1e-12)
        ref = mission.sample(want_tau + stage_t * scale)
        np.testing.assert_allclose(pos, ref.pos_enu_m, rtol=RTOL, atol=1e-10)
        np.testing.assert_allclose(vel, ref.vel_enu_m_s * scale, rtol=RTOL, atol=1e-12)
        np.testing.assert_allclose(acc, ref.acc_enu_m_s2 * scale * scale, rtol=RTOL, atol=1e-10)
        want_rel = ref.pos_enu_m - p0
        if clamp_m > 0.0:
            want_rel = clamp_cross_track(want_rel, ref.vel_enu_m_s * scale, clamp_m)
        np.testing.assert_allclose(rel, want_rel, rtol=RTOL, atol=1e-10)


@pytest.mark.parametrize("tracker_model", ["static", "auto", "constant_velocity"])
def test_nothing_compiles_after_the_warm_up(tracker_model: str) -> None:
    """A flight through obstacles, after warm_up, adds no signature to any kernel: no control
    tick (nor detection: each tracker model's update is a kernel) waits for numba's compiler
    (a new argument type, say a non-contiguous view or a writable detection, would)."""
    from numba.core.registry import CPUDispatcher

    from smpc_offboard.core import compiled
    from smpc_offboard.core.control import reference_kernel as rk
    from smpc_offboard.core.control import rows_kernel as rw
    from smpc_offboard.core.qp import kernels as qk
    from smpc_offboard.core.tracking import kernels as tk
    from smpc_offboard.core.tracking.tracker import TrackerConfig
    from tools.sim import SimOptions, fly

    compiled.warm_up()
    dispatchers = {f"{m.__name__}.{k}": v for m in (rk, rw, qk, tk) for k, v in vars(m).items()
                   if isinstance(v, CPUDispatcher)}
    assert len(dispatchers) >= 12
    before = {k: len(v.signatures) for k, v in dispatchers.items()}
    sc = load_scenario(ROOT / "scenarios/short.toml")
    fl = fly(sc, None, SimOptions(seed=2, seconds=12.0), TrackerConfig(model=tracker_model))  # type: ignore[arg-type]
    assert fl.score.goal_reached or len(fl.t) > 400
    after = {k: len(v.signatures) for k, v in dispatchers.items()}
    assert after == before, {k: (before[k], after[k]) for k in before if after[k] != before[k]}
