import numpy as np
import pytest
from scipy.stats import binom

from smpc_offboard import chance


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
