import numpy as np
import pytest
from scipy.stats import binom

from smpc_offboard.core import chance


@pytest.mark.parametrize("delta", [0.05, 0.15, 0.35])
@pytest.mark.parametrize("cov", [[[1.0, 0.0], [0.0, 1.0]], [[0.3, 0.1], [0.1, 2.0]], [[4.0, -1.0], [-1.0, 1.0]]])
def test_violation_rate_matches_delta(delta: float, cov: list) -> None:
    """With the constraint active, sampled obstacles violate the half-space at rate delta."""
    rng = np.random.default_rng(int(delta * 1000) + int(cov[0][0] * 10))
    mu = np.array([2.0, -1.0])
    sig = np.asarray(cov)
    lin = np.array([-4.0, 3.0])
    a = chance.normals(lin[None], mu[None])[0]
    r_obs, r_safe = 5.0, 0.5
    b = chance.half_space_offsets(a[None], mu[None], sig[None], r_obs, r_safe, delta)[0]
    x = a * (b - a @ mu) + mu  # a point exactly on the tightened boundary: a^T x = b
    assert a @ x == pytest.approx(b)
    n = 40000
    samples = rng.multivariate_normal(mu, sig, size=n)
    rate = chance.violation_rate(x, a, samples, r_obs + r_safe)
    lo, hi = binom.interval(0.999, n, delta)
    assert lo / n <= rate <= hi / n, (rate, delta)


def test_zero_covariance_is_the_deterministic_tangent() -> None:
    a = np.array([[1.0, 0.0]])
    b = chance.half_space_offsets(a, np.zeros((1, 2)), np.zeros((1, 2, 2)), 5.0, 0.5, 0.15)
    assert b[0] == pytest.approx(5.5)


def test_delta_one_half_has_no_back_off_and_bad_delta_rejected() -> None:
    assert chance.tightening_factor(0.5) == 0.0
    with pytest.raises(ValueError):
        chance.tightening_factor(0.0)
    with pytest.raises(ValueError):
        chance.tightening_factor(0.7)


def test_dead_ahead_normal_is_turned_to_the_chosen_side() -> None:
    d = np.array([1.0, 0.0])
    mu = np.array([[10.0, 0.0]] * 3)
    lin = np.array([[0.0, 0.0], [2.0, 0.0], [12.0, 0.0]])  # two ahead, the last past it
    a = chance.normals(lin, mu)
    out = chance.steer_dead_ahead(a, lin, mu, d, side=1.0, min_angle_rad=np.deg2rad(35))
    assert out[0] @ np.array([0.0, 1.0]) == pytest.approx(np.sin(np.deg2rad(35)))
    np.testing.assert_allclose(out[2], a[2])  # behind: unchanged
    right = chance.steer_dead_ahead(a, lin, mu, d, side=-1.0, min_angle_rad=np.deg2rad(35))
    assert right[0][1] < 0


def test_side_hysteresis() -> None:
    d = np.array([1.0, 0.0])
    s = chance.choose_side(np.array([-5.0, 0.1]), d, None, 1.0)
    assert s == 1.0
    assert chance.choose_side(np.array([-5.0, -0.5]), d, s, 1.0) == 1.0   # within hysteresis
    assert chance.choose_side(np.array([-5.0, -1.5]), d, s, 1.0) == -1.0  # clearly the other side


def test_vectorized_steering_equals_per_obstacle() -> None:
    rng = np.random.default_rng(0)
    lin = rng.normal(size=(8, 2)) * 5
    mus = rng.normal(size=(4, 8, 2)) * 5
    d = np.array([0.8, 0.6])
    sides = np.array([1.0, -1.0, 1.0, -1.0])
    a = chance.normals(lin[None], mus)
    many = chance.steer_dead_ahead_many(a, lin, mus, d, sides, 0.6)
    one = np.stack([chance.steer_dead_ahead(a[k], lin, mus[k], d, sides[k], 0.6) for k in range(4)])
    np.testing.assert_allclose(many, one)
    assert not np.allclose(many, a)  # some normals were turned: the case is exercised


def test_risk_allocation_inverts_the_collision_probability() -> None:
    """A plan on the boundary of a row tightened for delta collides (the true obstacle within
    r_obs) with probability 1 - Phi(Phi^-1(1 - delta) + r_safe / sigma): the allocation gives
    back the delta of a wanted probability, and with r_safe = 0 it is the probability itself."""
    from scipy.stats import norm

    from smpc_offboard.core.chance import row_delta_for_collision_risk

    for p, sigma, r_safe in ((1e-3, 1.0, 0.5), (0.01, 0.3, 0.5), (0.05, 2.0, 0.2)):
        d = float(row_delta_for_collision_risk(np.array(p), np.array(sigma), r_safe))
        assert norm.sf(norm.isf(d) + r_safe / sigma) == pytest.approx(p, rel=1e-9)
        assert d > p  # the safety radius buys part of the risk
    assert float(row_delta_for_collision_risk(np.array(0.02), np.array(1.0), 0.0)) == pytest.approx(0.02)


def test_collision_probability_of_a_point_on_a_risk_allocated_boundary() -> None:
    """A point on the boundary of a row tightened for the delta of per-step risk p (its
    margin beyond r_obs is r_safe + Phi^-1(1 - delta) sigma) has collision probability p: the
    flight budget's ledger and its allocation are one model. Hand values: margin 0 -> 0.5,
    margin sigma -> 1 - Phi(1) = 0.158655."""
    from scipy.stats import norm

    from smpc_offboard.core.chance import collision_probability, row_delta_for_collision_risk

    assert float(collision_probability(np.array(0.0), np.array(1.0))) == pytest.approx(0.5)
    assert float(collision_probability(np.array(2.0), np.array(2.0))) == pytest.approx(0.158655, abs=1e-6)
    for p, sigma, r_safe in ((1e-4, 1.0, 0.5), (3e-3, 0.4, 0.5), (0.02, 1.5, 0.0)):
        d = float(row_delta_for_collision_risk(np.array(p), np.array(sigma), r_safe))
        margin = r_safe + norm.isf(d) * sigma
        assert float(collision_probability(np.array(margin), np.array(sigma))) == pytest.approx(p, rel=1e-9)


def test_per_row_deltas_tighten_each_obstacle_by_its_own() -> None:
    from smpc_offboard.core.chance import half_space_offsets

    a = np.tile([1.0, 0.0], (2, 3, 1))
    mu = np.zeros((2, 3, 2))
    cov = np.tile(np.eye(2), (2, 3, 1, 1))
    b = half_space_offsets(a, mu, cov, 1.0, 0.5, np.array([[0.5], [0.0228]]))
    np.testing.assert_allclose(b[0], 1.5, atol=1e-12)           # delta 0.5: no back-off
    np.testing.assert_allclose(b[1], 1.5 + 2.0, atol=2e-3)      # Phi^-1(1 - 0.0228) = 2


def test_half_space_offsets_take_the_callers_spread() -> None:
    """The controller passes the spread it computed for the allocation: the same offsets,
    and a different spread is the one used (known answer: back-off z * sqrt(spread))."""
    from smpc_offboard.core.chance import half_space_offsets, normal_spread

    rng = np.random.default_rng(3)
    a = rng.normal(size=(2, 4, 2))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    mu = rng.normal(size=(2, 4, 2))
    l_ = rng.normal(size=(2, 4, 2, 2))
    cov = l_ @ np.swapaxes(l_, -1, -2)
    deltas = np.array([[0.05], [0.01]])
    own = half_space_offsets(a, mu, cov, 1.0, 0.5, deltas)
    np.testing.assert_array_equal(half_space_offsets(a, mu, cov, 1.0, 0.5, deltas, normal_spread(a, cov)), own)
    quadrupled = half_space_offsets(a, mu, cov, 1.0, 0.5, deltas, 4.0 * normal_spread(a, cov))
    base = np.sum(a * mu, axis=-1) + 1.5
    np.testing.assert_allclose(quadrupled - base, 2.0 * (own - base), rtol=1e-12)
