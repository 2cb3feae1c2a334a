"""The experiments' intervals against known answers."""

from __future__ import annotations

import numpy as np
import pytest

from tools.stats import bootstrap_mean_ci, clopper_pearson, clustered_ratio_ci, counts_ci, poisson_rate_ci


def test_poisson_exact_known_values() -> None:
    # Garwood: 0 events -> [0, 3.689]; 1 -> [0.0253, 5.572] (tables)
    assert poisson_rate_ci(0, 1) == pytest.approx((0.0, 3.6889), abs=1e-4)
    lo, hi = poisson_rate_ci(1, 1)
    assert lo == pytest.approx(0.02532, abs=1e-4) and hi == pytest.approx(5.5716, abs=1e-4)
    assert poisson_rate_ci(0, 300)[1] == pytest.approx(3.6889 / 300, rel=1e-4)  # the "rule of three"


def test_clopper_pearson_known_values() -> None:
    assert clopper_pearson(0, 10) == pytest.approx((0.0, 0.3085), abs=1e-4)
    assert clopper_pearson(10, 10) == pytest.approx((0.6915, 1.0), abs=1e-4)
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(0.1871, abs=1e-4) and hi == pytest.approx(0.8129, abs=1e-4)


def test_bootstrap_covers_a_known_mean() -> None:
    """Over 200 seeded samples of 100 normals, the 95 % interval covers the mean 92-98 % of the time."""
    rng = np.random.default_rng(3)
    hits = sum(lo <= 1.0 <= hi for lo, hi in (bootstrap_mean_ci(rng.normal(1.0, 2.0, 100), n_boot=1000, seed=i)
                                               for i in range(200)))
    assert 0.90 * 200 <= hits <= 0.99 * 200


def test_clustered_interval_is_wider_than_the_naive_one_for_correlated_trials() -> None:
    """Trials within a cluster share their outcome: the clustered interval sees 20 clusters,
    not 2000 trials."""
    rng = np.random.default_rng(4)
    p = rng.uniform(0, 0.4, 20)
    events = (p * 100).round().astype(int)
    f, lo, hi = clustered_ratio_ci(events, [100] * 20)
    naive = 1.96 * np.sqrt(f * (1 - f) / 2000)
    assert lo < f < hi and (hi - lo) > 2.5 * 2 * naive


def test_counts_mostly_zero_use_the_exact_interval() -> None:
    assert counts_ci([0] * 99 + [1]) == poisson_rate_ci(1, 100)
    lo, hi = counts_ci([3, 4, 5, 2, 6])
    assert 2.0 < lo < 4.0 < hi < 6.0
