"""The chance constraints of eq. 4-6 (core.chance): known answers and sampled rates."""

import numpy as np
import pytest
from scipy.stats import binom, norm

from smpc_offboard.core import chance


def _row(lin: np.ndarray, mu: np.ndarray, cov: np.ndarray, r_obs: float, r_safe: float, delta: float
         ) -> tuple[np.ndarray, float]:
    off, dist, _ = chance.clearances(lin[None], mu[None, None], np.array([r_obs]))
    a = chance.unit_normals(off, dist)
    spread = chance.normal_spread(a, cov[None, None])
    b, _ = chance.half_space_offsets(a, mu[None, None], np.array([r_obs]), r_safe,
                                     np.array([chance.back_off_factor(delta)]), spread)
    return a[0, 0], float(b[0, 0])


@pytest.mark.parametrize("delta", [0.05, 0.15, 0.35])
@pytest.mark.parametrize("cov", [[[1.0, 0.0], [0.0, 1.0]], [[0.3, 0.1], [0.1, 2.0]], [[4.0, -1.0], [-1.0, 1.0]]])
def test_violation_rate_matches_delta(delta: float, cov: list) -> None:
    """With the constraint active, sampled obstacles violate the half-space at rate delta."""
    rng = np.random.default_rng(int(delta * 1000) + int(cov[0][0] * 10))
    mu, sig, lin = np.array([2.0, -1.0]), np.asarray(cov), np.array([-4.0, 3.0])
    r_obs, r_safe = 5.0, 0.5
    a, b = _row(lin, mu, sig, r_obs, r_safe, delta)
    x = a * (b - a @ mu) + mu  # a point exactly on the tightened boundary: a' x = b
    assert a @ x == pytest.approx(b)
    n = 40000
    samples = rng.multivariate_normal(mu, sig, size=n)
    rate = float(np.mean((x - samples) @ a < r_obs + r_safe))
    lo, hi = binom.interval(0.999, n, delta)
    assert lo / n <= rate <= hi / n, (rate, delta)


def test_zero_covariance_is_the_deterministic_tangent() -> None:
    a, b = _row(np.array([7.0, 0.0]), np.zeros(2), np.zeros((2, 2)), 5.0, 0.5, 0.15)
    np.testing.assert_allclose(a, [1.0, 0.0])
    assert b == pytest.approx(5.5)


def test_back_off_factor_known_answers_and_bad_delta_rejected() -> None:
    assert chance.back_off_factor(0.5) == 0.0
    assert chance.back_off_factor(0.0227501319) == pytest.approx(2.0, abs=1e-6)   # Phi(2) = 0.97725
    np.testing.assert_allclose(chance.back_off_factor(np.array([0.5, 0.158655254, 1e-30])), [0.0, 1.0, 7.034],
                               atol=1e-3)  # an array is clipped to (0, 0.5]: 1e-12 gives 7.03
    for bad in (0.0, 0.7, -0.1):
        with pytest.raises(ValueError):
            chance.back_off_factor(bad)


def test_a_point_on_the_mean_gets_a_normal_not_nan() -> None:
    a = chance.unit_normals(np.zeros((1, 2, 2)), np.zeros((1, 2)))
    np.testing.assert_array_equal(a, [[[0.0, 1.0], [0.0, 1.0]]])


def test_dead_ahead_normal_is_turned_to_the_chosen_side() -> None:
    d = np.array([1.0, 0.0])
    mu = np.array([[[10.0, 0.0]] * 3])
    lin = np.array([[0.0, 0.0], [2.0, 0.0], [12.0, 0.0]])  # two ahead, the last past it
    off, dist, _ = chance.clearances(lin, mu, np.array([1.0]))
    a = chance.unit_normals(off, dist)
    out = chance.steer_dead_ahead(a, lin, mu, d, np.array([1.0]), np.deg2rad(35))
    np.testing.assert_allclose(out[0, 0], [-np.cos(np.deg2rad(35)), np.sin(np.deg2rad(35))])
    np.testing.assert_allclose(out[0, 2], a[0, 2])  # behind: unchanged
    right = chance.steer_dead_ahead(a, lin, mu, d, np.array([-1.0]), np.deg2rad(35))
    assert right[0, 0, 1] < 0
    # a normal already turned further than the angle is left as it is
    wide = np.array([[[-0.5, np.sqrt(0.75)]] * 3])
    np.testing.assert_array_equal(chance.steer_dead_ahead(wide, lin, mu, d, np.array([1.0]), np.deg2rad(35)), wide)


def test_side_hysteresis() -> None:
    left = np.array([0.0, 1.0])   # travel along +x
    rel = np.array([[-5.0, 0.1], [-5.0, -0.5], [-5.0, -1.5], [-5.0, -0.1]])
    np.testing.assert_array_equal(chance.choose_sides(rel, left, np.array([0.0, 1.0, 1.0, 0.0]), 1.0),
                                  [1.0, 1.0, -1.0, -1.0])  # fresh, within hysteresis, clearly over, fresh


def test_relative_offsets_and_the_recovery_ramp() -> None:
    """b - a' p0; a row the vehicle is past (> 0) becomes the ramp a' v t + a t^2 / 2."""
    a = np.tile([1.0, 0.0], (1, 3, 1))
    b = np.array([[12.0, 12.0, 8.0]])
    t = np.array([0.1, 0.2, 0.3])
    p0, v = np.array([10.0, 0.0]), np.array([-1.0, 0.0])
    np.testing.assert_allclose(chance.relative_offsets(a, b, p0, v, t, 0.0), [[2.0, 2.0, -2.0]])
    ramp = -1.0 * t + 0.5 * 2.0 * t ** 2
    np.testing.assert_allclose(chance.relative_offsets(a, b, p0, v, t, 2.0), [[ramp[0], ramp[1], -2.0]])


def test_risk_allocation_inverts_the_collision_probability() -> None:
    """A plan on the boundary of a row tightened for delta collides (the true obstacle within
    r_obs) with probability 1 - Phi(Phi^-1(1 - delta) + r_safe / sigma): the allocation gives
    back the delta of a wanted probability, and with r_safe = 0 it is the probability itself."""
    for p, sigma, r_safe in ((1e-3, 1.0, 0.5), (0.01, 0.3, 0.5), (0.05, 2.0, 0.2)):
        d = float(chance.row_delta_for_collision_risk(np.array(p), np.array(sigma), r_safe))
        assert norm.sf(norm.isf(d) + r_safe / sigma) == pytest.approx(p, rel=1e-9)
        assert d > p  # the safety radius buys part of the risk
    assert float(chance.row_delta_for_collision_risk(np.array(0.02), np.array(1.0), 0.0)) == pytest.approx(0.02)


def test_collision_probability_of_a_point_on_a_risk_allocated_boundary() -> None:
    """A point on the boundary of a row tightened for the delta of per-step risk p has
    collision probability p: the ledger and the allocation are one model. Hand values:
    margin 0 -> 0.5, margin sigma -> 1 - Phi(1) = 0.158655."""
    assert float(chance.collision_probability(np.array(0.0), np.array(1.0))) == pytest.approx(0.5)
    assert float(chance.collision_probability(np.array(2.0), np.array(2.0))) == pytest.approx(0.158655, abs=1e-6)
    for p, sigma, r_safe in ((1e-4, 1.0, 0.5), (3e-3, 0.4, 0.5), (0.02, 1.5, 0.0)):
        d = float(chance.row_delta_for_collision_risk(np.array(p), np.array(sigma), r_safe))
        margin = r_safe + norm.isf(d) * sigma
        assert float(chance.collision_probability(np.array(margin), np.array(sigma))) == pytest.approx(p, rel=1e-9)


def test_per_obstacle_back_off_factors() -> None:
    a = np.tile([1.0, 0.0], (2, 3, 1))
    mu = np.zeros((2, 3, 2))
    spread = chance.normal_spread(a, np.tile(np.eye(2), (2, 3, 1, 1)))
    z = np.asarray(chance.back_off_factor(np.array([0.5, 0.0227501319])))
    b, base = chance.half_space_offsets(a, mu, np.array([1.0, 1.0]), 0.5, z, spread)
    np.testing.assert_allclose(b[0], 1.5, atol=1e-12)            # delta 0.5: no back-off
    np.testing.assert_allclose(b[1], 1.5 + 2.0, atol=1e-6)       # Phi^-1(1 - 0.02275) = 2
    np.testing.assert_allclose(base, 1.0)


def test_gap_room_known_answer() -> None:
    """Two obstacles of radius 5 whose centres are 14 m apart leave a 4 m gap: with r_safe 0.5
    and a 1 m strip, each may back off (4 - 1 - 1) / 2 = 1 m; a third far away does not count."""
    means = np.array([[0.0, 0.0], [14.0, 0.0], [100.0, 100.0]])
    room = chance.gap_room(means, np.array([5.0, 5.0, 5.0]), np.array([0, 1]), 0.5, 1.0)
    np.testing.assert_allclose(room, [1.0, 1.0])
    assert chance.nearest_distance(np.array([[3.0, 4.0]]), means)[0] == pytest.approx(5.0)


def test_plan_on_rows() -> None:
    a = np.tile([1.0, 0.0], (1, 12, 1))
    b = np.full((1, 12), 1.0)
    plan = np.zeros((12, 2))
    plan[:, 0] = np.linspace(0.9, 3.0, 12)
    resid, boundary, held = chance.plan_on_rows(a, b, plan, near_stages=10)
    np.testing.assert_allclose(resid[0], plan[:, 0] - 1.0)
    assert boundary[0, 0] and not boundary[0, 1:].any() and held
    assert not chance.plan_on_rows(a, b - 1.0, plan, near_stages=10)[2]
