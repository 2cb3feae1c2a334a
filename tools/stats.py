"""Intervals for Monte Carlo results (seeded, exact where counts are mostly zero).

- `bootstrap_mean_ci`: percentile bootstrap of a mean over seeds (one value per seed);
- `poisson_rate_ci`: the exact (Garwood) interval of a rate, total count over units: for
  collision steps per flight, where most flights have none and a bootstrap of zeros says
  nothing;
- `clopper_pearson`: the exact interval of a proportion (collision-free flights, goals);
- `clustered_ratio_ci`: a frequency pooled over many correlated trials (stages within a
  flight), bootstrapped by resampling whole clusters (flights);
- `ledger`: a controller's own expected count per flight against the counted one, with the
  interval of the counted mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import beta, chi2


def bootstrap_mean_ci(x: Sequence[float], level: float = 0.95, n_boot: int = 4000,
                      seed: int = 0) -> tuple[float, float]:
    a = np.asarray(x, dtype=float)
    if len(a) == 0:
        return (float("nan"), float("nan"))
    if np.all(a == a[0]):
        return (float(a[0]), float(a[0]))
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, len(a), (n_boot, len(a)))].mean(axis=1)
    q = (1.0 - level) / 2.0
    return (float(np.quantile(means, q)), float(np.quantile(means, 1.0 - q)))


def poisson_rate_ci(total: int, units: int, level: float = 0.95) -> tuple[float, float]:
    """Exact interval of the rate per unit of a Poisson count (Garwood)."""
    if units <= 0:
        return (float("nan"), float("nan"))
    a = 1.0 - level
    lo = 0.0 if total == 0 else chi2.ppf(a / 2.0, 2 * total) / 2.0
    hi = chi2.ppf(1.0 - a / 2.0, 2 * total + 2) / 2.0
    return (float(lo) / units, float(hi) / units)


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact interval of a proportion k / n."""
    if n <= 0:
        return (float("nan"), float("nan"))
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2.0, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a / 2.0, k + 1, n - k))
    return (lo, hi)


def clustered_ratio_ci(events: Sequence[int], trials: Sequence[int], level: float = 0.95, n_boot: int = 4000,
                       seed: int = 0) -> tuple[float, float, float]:
    """(pooled frequency, lo, hi) of sum(events) / sum(trials), resampling clusters."""
    e, n = np.asarray(events, dtype=float), np.asarray(trials, dtype=float)
    if n.sum() <= 0:
        return (float("nan"), float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(e), (n_boot, len(e)))
    tot = n[idx].sum(axis=1)
    ratios = e[idx].sum(axis=1) / np.where(tot > 0, tot, np.nan)
    q = (1.0 - level) / 2.0
    return (float(e.sum() / n.sum()), float(np.nanquantile(ratios, q)), float(np.nanquantile(ratios, 1.0 - q)))


def counts_ci(counts: Sequence[int], level: float = 0.95) -> tuple[float, float]:
    """The interval of a mean count per flight: exact Poisson when most flights count zero,
    else a bootstrap over flights (counts cluster within a flight: over-dispersed)."""
    c = np.asarray(counts, dtype=int)
    if len(c) == 0:
        return (float("nan"), float("nan"))
    if np.mean(c == 0) >= 0.5:
        return poisson_rate_ci(int(c.sum()), len(c), level)
    return bootstrap_mean_ci(c.astype(float).tolist(), level)


def ledger(expected: Sequence[float], counted: Sequence[int], level: float = 0.95) -> dict[str, Any]:
    """The ledger's honesty: the mean expected count per flight (what the controller says it
    spent) against the counted mean with its interval (counts_ci). `ratio` is counted over
    expected (> 1: more than it said; None when it expected nothing); `verdict` says where
    the expectation lies against the counted interval: `inside`, `under` (the count is
    higher than the ledger said: it under-reports) or `over`."""
    e = np.asarray(expected, dtype=float)
    c = np.asarray(counted, dtype=int)
    if len(e) != len(c) or len(c) == 0:
        raise ValueError("ledger: one expected and one counted value per flight, at least one flight")
    lo, hi = counts_ci(c.tolist(), level)
    exp_mean, cnt_mean = float(e.mean()), float(c.mean())
    verdict = "inside" if lo <= exp_mean <= hi else "under" if exp_mean < lo else "over"
    return {"flights": len(c), "expected_mean": exp_mean, "counted_mean": cnt_mean, "counted_ci95": (lo, hi),
            "ratio": cnt_mean / exp_mean if exp_mean > 0 else None, "verdict": verdict}
