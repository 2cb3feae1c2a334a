"""How far the vehicle ends up from its own plans, measured online: the covariance it publishes.

A plan says where the vehicle will be k stages on; when that time comes the vehicle is
somewhere else by e_k. `TrackingError` keeps the plans of the last horizon (one per MPC step),
and as each checkpoint stage's time passes, folds e_k e_k' into a running mean (weight
`weight`) per checkpoint; the covariance of any stage is interpolated between checkpoints,
floored, plus the variance of the vehicle's placement in the world (placement errors count
for every receiver), its largest eigenvalue capped at `max_variance_m2`.

The error is measured up to `horizon_s` ahead, and grows by `growth_m2_s` per second past it.
Why: beyond a second, e_k is mostly the receding horizon's revisions (the plan of 3 s ago
went straight on; the vehicle gave way), not tracking: measured in a 4-vehicle swap, 0.1-0.9
m^2 at 1 s but 3-16 m^2 at 2 s and 9-42 m^2 at 3 s. Published as such, the far stages become
walls of 3 sigma = 10-20 m around every vehicle, and past 100 m^2 the plan is implausible and
refused (the vehicle vanishes for its neighbours). A revision reaches them in the next plan
(plan_hz, their delay): the far stages need an allowance for it, not its worst case.
Pure: times and positions are passed in.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
CHECKPOINTS = (1, 2, 5, 10, 20, 30)   # stages at which the error is measured


@dataclass
class _Pending:
    t0: float
    positions_xy: F64               # (N+1, 2)
    left: list[int] = field(default_factory=list)


class TrackingError:
    def __init__(self, n_stages: int, dt_s: float, floor_m2: float = 0.01, placement_var_m2: float = 0.0,
                 weight: float = 0.02, initial_m2: float = 0.25, horizon_s: float = math.inf,
                 growth_m2_s: float = 0.0, max_variance_m2: float = math.inf) -> None:
        self.n, self.dt = n_stages, dt_s
        self.floor, self.placement = floor_m2, placement_var_m2
        self.weight = weight
        self.growth, self.max_variance = growth_m2_s, max_variance_m2
        last = min(n_stages, int(math.floor(horizon_s / dt_s + 1e-9))) if math.isfinite(horizon_s) else n_stages
        self.checkpoints = [k for k in CHECKPOINTS if k <= last] or [max(1, last)]
        self.cov = {k: np.eye(2) * initial_m2 * k / n_stages for k in self.checkpoints}
        self.samples = dict.fromkeys(self.checkpoints, 0)
        self._pending: deque[_Pending] = deque()
        self._last_t0 = -np.inf

    def add_plan(self, t0: float, positions_enu_m: F64) -> None:
        """The plan just solved (its stage k at t0 + k dt); one kept per MPC step."""
        if t0 - self._last_t0 < self.dt - 1e-9:
            return
        self._last_t0 = t0
        self._pending.append(_Pending(t0, np.array(positions_enu_m[:, :2], dtype=float), list(self.checkpoints)))

    def observe(self, t: float, pos_enu_m: F64) -> None:
        """The vehicle's position at t: the errors of every checkpoint whose time has come."""
        xy = np.asarray(pos_enu_m, dtype=float)[:2]
        for p in self._pending:
            while p.left and t >= p.t0 + p.left[0] * self.dt:
                k = p.left.pop(0)
                e = xy - p.positions_xy[min(k, len(p.positions_xy) - 1)]
                w = max(self.weight, 1.0 / (self.samples[k] + 1))
                self.cov[k] = (1.0 - w) * self.cov[k] + w * np.outer(e, e)
                self.samples[k] += 1
        while self._pending and not self._pending[0].left:
            self._pending.popleft()

    def covs(self) -> F64:
        """(N+1, 2, 2): the covariance of the vehicle's position about its plan at each stage."""
        ks = np.array([0, *self.checkpoints], dtype=float)
        stack = np.array([np.zeros((2, 2)), *(self.cov[k] for k in self.checkpoints)])
        stages = np.arange(self.n + 1, dtype=float)
        out = np.empty((self.n + 1, 2, 2))
        for a in range(2):
            for b in range(2):
                out[:, a, b] = np.interp(stages, ks, stack[:, a, b])
        last = self.checkpoints[-1]
        past = np.maximum(stages - last, 0.0) * self.dt          # past the measured horizon, s
        out = 0.5 * (out + np.swapaxes(out, 1, 2)) + (self.floor + self.placement + self.growth * past)[:, None, None] \
            * np.eye(2)
        return cap_variance(out, self.max_variance)


def cap_variance(covs_m2: F64, max_variance_m2: float) -> F64:
    """Each covariance with its eigenvalues clipped at max_variance_m2 (its axes kept)."""
    if not math.isfinite(max_variance_m2):
        return covs_m2
    w, v = np.linalg.eigh(covs_m2)
    if float(w.max()) <= max_variance_m2:
        return covs_m2
    w = np.minimum(w, max_variance_m2)
    return np.einsum("nij,nj,nkj->nik", v, w, v)
