"""Dryden turbulence (the paper names it) as discrete shaping filters, seeded, no clock.

Longitudinal: H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s); lateral and vertical:
H(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) (L/V) s) / (1 + (L/V) s)^2, driven by white noise of
PSD pi (so each axis has standard deviation sigma), discretized by zero-order hold at the
plant step. V is a nominal airspeed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.scenario import WindSpec

F64 = NDArray[np.float64]


class DrydenWind:
    def __init__(self, spec: WindSpec, dt_s: float, seed: int, airspeed_m_s: float = 5.0) -> None:
        self.mean = np.asarray(spec.mean_enu_m_s, float)
        self.rng = np.random.default_rng(seed)
        self.dt = dt_s
        v = airspeed_m_s
        # here, not at the top: scipy.signal costs about a second of the mock's start-up, and
        # only a flight with wind needs it
        from scipy.signal import cont2discrete, tf2ss

        self.filters = []
        for axis in range(3):
            s, length = spec.sigma_m_s[axis], spec.length_scale_m[axis]
            tau = length / v
            if axis == 0:
                num, den = [s * np.sqrt(2 * length / (np.pi * v))], [tau, 1.0]
            else:
                k = s * np.sqrt(length / (np.pi * v))
                num, den = [k * np.sqrt(3) * tau, k], [tau * tau, 2 * tau, 1.0]
            a, b, c, d = tf2ss(num, den)
            ad, bd, cd, dd, _ = cont2discrete((a, b, c, d), dt_s, method="zoh")
            self.filters.append([ad, bd, cd, dd, np.zeros(ad.shape[0])])

    def step(self) -> F64:
        """Advance one plant step; returns the wind velocity (world ENU)."""
        out = np.empty(3)
        for i, f in enumerate(self.filters):
            ad, bd, cd, dd, x = f
            # The Dryden forms assume a one-sided spectrum: driving noise of PSD pi gives
            # variance sigma^2 (unit PSD would give sigma^2 / pi).
            n = self.rng.normal() * np.sqrt(np.pi / self.dt)
            out[i] = float((cd @ x)[0] + dd[0, 0] * n)
            f[4] = ad @ x + bd[:, 0] * n
        return self.mean + out
