"""The tracker's hot arithmetic, compiled (numba): two coarse kernels.

- `static_update`: the default-model filter's whole update for one detection (a 2-state
  Kalman filter with F = H = I: the random-walk prediction, the spread's running estimate, the
  update in Joseph form), one call instead of filterpy's forty small numpy calls. Its
  specification is filterpy's KalmanFilter: tests/test_tracker_kernels.py holds the kernel to
  it after every one of thousands of seeded detections, with a tolerance.
- `predict_rows`: every track's mean and covariance over the horizon (tracker.predict_many's
  formulas), run every control tick; tested against the plain numpy form.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def static_update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, q_var: float, predict: bool,
                  vv_sum: np.ndarray, corr_sum: np.ndarray, w: float, estimate_spread: bool,
                  initial_spread_m2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """One detection z folded into the static filter (x (2,), P (2,2)): the random-walk
    prediction P + q I when `predict` (the detection is newer), the spread's running sums
    (weight w) and the spread S = <v v'> - <P- + R> clipped PSD once `estimate_spread`
    (initial_spread_m2 I before), then the Kalman update with measurement noise R + S in
    Joseph form. Returns x, P, the two sums, S and the normalized innovation squared y' S^-1 y."""
    if predict:
        p = p + np.array([[q_var, 0.0], [0.0, q_var]])  # F P F' + Q with F = I
    nu = z - x
    vv_sum, corr_sum, spread = spread_update(nu, p, r, vv_sum, corr_sum, w, estimate_spread, initial_spread_m2)
    r_total = r + spread
    s_inn = p + r_total                                  # H P H' + R
    si = np.linalg.inv(s_inn)
    k = p @ si                                           # P H' S^-1
    x_new = x + k @ nu
    i_kh = np.eye(2) - k
    p_new = i_kh @ p @ i_kh.T + k @ r_total @ k.T        # Joseph form: stays symmetric PSD
    return x_new, p_new, vv_sum, corr_sum, spread, float(nu @ si @ nu)


@njit(cache=True)
def spread_update(nu: np.ndarray, p_prior: np.ndarray, r: np.ndarray, vv_sum: np.ndarray, corr_sum: np.ndarray,
                  w: float, estimate_spread: bool, initial_spread_m2: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle's spread around the static mean, from the innovations nu (2,): E[v v'] =
    P- + R + S, so S = <v v'> - <P- + R> over a window (running sums of weight w), symmetrized
    and clipped PSD; initial_spread_m2 I until `estimate_spread`. Returns the sums and S.
    The static model's (static_update) and the auto model's static member's (tracker.py)."""
    vv_sum = (1 - w) * vv_sum + w * np.outer(nu, nu)
    corr_sum = (1 - w) * corr_sum + w * (p_prior + r)
    if estimate_spread:
        s = vv_sum - corr_sum
        s = 0.5 * (s + s.T)
        ev, evec = np.linalg.eigh(s)
        return vv_sum, corr_sum, (evec * np.maximum(ev, 0.0)) @ evec.T
    return vv_sum, corr_sum, np.eye(2) * initial_spread_m2


@njit(cache=True)
def predict_rows(t: float, tau: np.ndarray, rows: np.ndarray, drift_m2_s: float, q: float, grace_s: float,
                 growth_unseen_m2_s: float) -> tuple[np.ndarray, np.ndarray]:
    """tracker.predict_many's arithmetic for K estimates, one row each (tracker._row: stamp,
    last seen, position, its covariance, velocity, E[dp dv'], the velocity's covariance, has a
    velocity, mixed, the auto model's mu_cv and mu_st): means (K, N, 2) and covariances
    (K, N, 2, 2) at t + tau (tracker.predict_estimate states the formulas)."""
    k_n, n = rows.shape[0], tau.shape[0]
    m = np.empty((k_n, n, 2))
    c = np.empty((k_n, n, 2, 2))
    eye = np.eye(2)
    for i in range(k_n):
        row = rows[i]
        stamp, pos, pc, vel = row[0], row[2:4], row[4:8].reshape(2, 2), row[8:10]
        ppv, vc = row[10:14].reshape(2, 2), row[14:18].reshape(2, 2)
        has_velocity, mixed, mu_cv, mu_st = row[18] != 0.0, row[19] != 0.0, row[20], row[21]
        unseen = np.maximum(t - row[1], 0.0)
        for k in range(n):
            h = np.maximum((t - stamp) + tau[k], 0.0)
            if has_velocity:
                g = q * h ** 3 / 3.0
                if mixed:
                    g = mu_cv * g + mu_st * drift_m2_s * h
                hh = h * h
                for a in range(2):
                    m[i, k, a] = pos[a] + h * vel[a]
                    for b in range(2):
                        c[i, k, a, b] = pc[a, b] + h * (ppv[a, b] + ppv[b, a]) + hh * vc[a, b] + g * eye[a, b]
            else:
                g = drift_m2_s * h
                for a in range(2):
                    m[i, k, a] = pos[a]
                    for b in range(2):
                        c[i, k, a, b] = pc[a, b] + g * eye[a, b]
            if unseen > grace_s:
                g = growth_unseen_m2_s * ((unseen + tau[k]) - grace_s)
                for a in range(2):
                    for b in range(2):
                        c[i, k, a, b] = c[i, k, a, b] + g * eye[a, b]
            sym = 0.5 * (c[i, k, 0, 1] + c[i, k, 1, 0])   # symmetric: the sum of pc's and ppv's halves
            c[i, k, 0, 1] = c[i, k, 1, 0] = sym
    return m, c


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels with the tracker's argument types."""
    eye = np.eye(2)
    z = np.ones(2)
    z.setflags(write=False)  # a Detection's position is read-only: its own specialization
    for spread in (False, True):
        static_update(np.zeros(2), eye.copy(), z, 0.04 * eye, 0.001, spread, np.zeros((2, 2)),
                      np.zeros((2, 2)), 0.5, spread, 1.0)
        spread_update(np.ones(2), eye.copy(), 0.04 * eye, np.zeros((2, 2)), np.zeros((2, 2)), 0.5, spread, 1.0)
    predict_rows(1.0, np.ones(3), np.ones((2, 22)), 0.1, 0.1, 1.0, 0.1)
