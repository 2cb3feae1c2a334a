"""The tracker's hot arithmetic, compiled (numba): a few coarse kernels.

- `static_update`: the default-model filter's whole update for one detection (a 2-state
  Kalman filter with F = H = I: the random-walk prediction, the spread's running estimate, the
  update in Joseph form), one call instead of filterpy's forty small numpy calls. Its
  specification is filterpy's KalmanFilter: tests/test_tracker_kernels.py holds the kernel to
  it after every one of thousands of seeded detections, with a tolerance.
- `cv_update`, `imm_update`: the constant-velocity model's and auto's whole update for one
  detection (auto: the IMM's mixing, both members' predictions and Kalman updates, the static
  member's spread, the likelihoods, the mode probabilities and the mixture), specified by
  filterpy's KalmanFilter and IMMEstimator and held to them in the same way.
- `predict_rows`: every track's mean and covariance over the horizon (tracker.predict_many's
  formulas), run every control tick; tested against the plain numpy form.
"""

from __future__ import annotations

import sys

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


# --- the velocity models: constant velocity, and auto's IMM of a static and a constant-velocity member.
# State [x, vx, y, vy]; H picks the positions. Plain arithmetic, with filterpy's KalmanFilter and
# IMMEstimator as the specification (tests/test_tracker_kernels.py).
_LOG_2PI = float(np.log(2.0 * np.pi))
_FLOAT_MIN = sys.float_info.min


@njit(cache=True)
def static4_fq(dt: float, drift_m2_s: float) -> tuple[np.ndarray, np.ndarray]:
    """auto's static member over dt: position random walk (drift dt), velocity held at zero
    (its variance 1e-9 keeps P invertible)."""
    f = np.zeros((4, 4))
    f[0, 0] = f[2, 2] = 1.0
    q = np.zeros((4, 4))
    q[0, 0] = q[2, 2] = drift_m2_s * dt
    q[1, 1] = q[3, 3] = 1e-9
    return f, q


@njit(cache=True)
def cv_fq(dt: float, accel_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant velocity over dt with white-noise acceleration of spectral density accel_psd:
    per axis F = [[1, dt], [0, 1]], Q = psd [[dt^3/3, dt^2/2], [dt^2/2, dt]]."""
    f = np.eye(4)
    q = np.zeros((4, 4))
    for a in (0, 2):
        f[a, a + 1] = dt
        q[a, a] = accel_psd * dt ** 3 / 3.0
        q[a, a + 1] = q[a + 1, a] = accel_psd * dt ** 2 / 2.0
        q[a + 1, a + 1] = accel_psd * dt
    return f, q


@njit(cache=True)
def _h4() -> np.ndarray:
    h = np.zeros((2, 4))
    h[0, 0] = h[1, 2] = 1.0
    return h


@njit(cache=True)
def _block(p: np.ndarray, i: int, j: int) -> np.ndarray:
    """The 2x2 block of a 4x4 covariance over the axes' components i and j (0 position, 1 velocity)."""
    out = np.empty((2, 2))
    for a in range(2):
        for b in range(2):
            out[a, b] = p[2 * a + i, 2 * b + j]
    return out


@njit(cache=True)
def late_noise(r: np.ndarray, p: np.ndarray, dt: float, accel_psd: float) -> np.ndarray:
    """A detection older than the state (dt < 0) is used at the state's time, its noise
    inflated by the motion over the lag: R + lag^2 Pvv + psd lag^3/3 I."""
    lag = -dt
    return r + lag * lag * _block(p, 1, 1) + accel_psd * lag ** 3 / 3.0 * np.eye(2)


@njit(cache=True)
def kf_update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """filterpy's KalmanFilter.update of a velocity-model state with H = _h4() (Joseph form).
    Returns x, P, the NIS y' S^-1 y and the log-likelihood of y under N(0, S) (scipy's
    multivariate_normal.logpdf, allow_singular: eigenvalues below its cutoff are left out)."""
    h = _h4()
    y = z - h @ x
    pht = p @ h.T
    s = h @ pht + r
    si = np.linalg.inv(s)
    k = pht @ si
    i_kh = np.eye(4) - k @ h
    p_new = i_kh @ p @ i_kh.T + k @ r @ k.T
    ev, evec = np.linalg.eigh(s)
    keep = ev > 1e6 * np.finfo(np.float64).eps * np.max(np.abs(ev))
    u = evec.T @ y
    log_like = -0.5 * (np.sum(keep) * _LOG_2PI + np.sum(np.log(ev[keep])) + np.sum(u[keep] ** 2 / ev[keep]))
    return x + k @ y, p_new, float(y @ si @ y), log_like


@njit(cache=True)
def cv_update(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, dt: float, accel_psd: float
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """The constant-velocity model's update for one detection dt after the state: filterpy's
    predict (dt > 0), the late detection's noise (dt < 0), its update. Returns x, P, the NIS."""
    if dt > 0.0:
        f, q = cv_fq(dt, accel_psd)
        x_new, p_new, nis, _ = kf_update(f @ x, f @ p @ f.T + q, z, r)
    elif dt < 0.0:
        x_new, p_new, nis, _ = kf_update(x, p, z, late_noise(r, p, dt, accel_psd))
    else:
        x_new, p_new, nis, _ = kf_update(x, p, z, r)
    return x_new, p_new, nis


@njit(cache=True)
def mixture(xs: np.ndarray, ps: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The moment-matched mixture of the members' Gaussians (xs (m, 4), ps (m, 4, 4)), weights w."""
    x = np.zeros(4)
    for i in range(w.shape[0]):
        x += w[i] * xs[i]
    p = np.zeros((4, 4))
    for i in range(w.shape[0]):
        y = xs[i] - x
        p += w[i] * (np.outer(y, y) + ps[i])
    return x, p


@njit(cache=True)
def imm_predict(xs: np.ndarray, ps: np.ndarray, mu: np.ndarray, trans: np.ndarray, dt: float, drift_m2_s: float,
                accel_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """filterpy's IMMEstimator.predict: member j starts from the mixture of the members with
    weights omega[i, j] = M[i, j] mu_i / cbar_j (cbar = mu M), then is predicted over dt with
    its F and Q (member 0 static4_fq, member 1 cv_fq). Returns the members' priors."""
    cbar = mu @ trans
    xs_prior, ps_prior = np.empty((2, 4)), np.empty((2, 4, 4))
    for j in range(2):
        x0, p0 = mixture(xs, ps, trans[:, j] * mu / cbar[j])
        f, q = static4_fq(dt, drift_m2_s) if j == 0 else cv_fq(dt, accel_psd)
        xs_prior[j], ps_prior[j] = f @ x0, f @ p0 @ f.T + q
    return xs_prior, ps_prior


@njit(cache=True)
def imm_update(xs: np.ndarray, ps: np.ndarray, mu: np.ndarray, trans: np.ndarray, p_mixed: np.ndarray,
               z: np.ndarray, r: np.ndarray, dt: float, drift_m2_s: float, accel_psd: float,
               vv_sum: np.ndarray, corr_sum: np.ndarray, w: float, estimate_spread: bool, initial_spread_m2: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                          np.ndarray, float]:
    """auto's whole update for one detection z, dt after the state: filterpy's IMMEstimator
    predict (dt > 0, imm_predict) or the late detection's noise (dt < 0, from the mixture's
    covariance p_mixed), then its update: the static member's spread S from its innovation
    (spread_update), each member's Kalman update (the static one's noise R + S, the CV one's
    R), mu = cbar * likelihood normalized, the mixture. Members (static, constant velocity):
    xs (2, 4), ps (2, 4, 4), mode probabilities mu, switching matrix `trans` (M). Returns xs,
    ps, mu, the mixture's x and P, the spread's two sums, S, and the NIS of the likelier member."""
    if dt > 0.0:
        xs_prior, ps_prior = imm_predict(xs, ps, mu, trans, dt, drift_m2_s, accel_psd)
    else:
        xs_prior, ps_prior = xs.copy(), ps.copy()
    r_used = late_noise(r, p_mixed, dt, accel_psd) if dt < 0.0 else r.copy()
    nu = z - _h4() @ xs_prior[0]
    vv_sum, corr_sum, spread = spread_update(nu, _block(ps_prior[0], 0, 0), r_used, vv_sum, corr_sum, w,
                                             estimate_spread, initial_spread_m2)
    xs_post, ps_post = np.empty((2, 4)), np.empty((2, 4, 4))
    like, nis = np.empty(2), np.empty(2)
    for i in range(2):
        r_i = r_used + spread if i == 0 else r_used
        xs_post[i], ps_post[i], nis[i], log_like = kf_update(xs_prior[i], ps_prior[i], z, r_i)
        like[i] = np.exp(log_like)
        if like[i] == 0.0:  # filterpy's floor: an underflowed likelihood is the smallest normal float
            like[i] = _FLOAT_MIN
    mu_post = (mu @ trans) * like
    mu_post /= np.sum(mu_post)
    x, p = mixture(xs_post, ps_post, mu_post)
    return xs_post, ps_post, mu_post, x, p, vv_sum, corr_sum, spread, nis[np.argmax(mu_post)]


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
    # the velocity models (tracker.py's arrays: C-contiguous, the detection's position read-only)
    xs, ps, mu = np.zeros((2, 4)), np.array([np.eye(4), np.eye(4)]), np.array([0.5, 0.5])
    x, p = mixture(xs, ps, mu)
    trans = np.array([[0.99, 0.01], [0.01, 0.99]])
    for dt in (0.05, 0.0, -0.02):  # predicted, fused at the stamp, late (one signature: the branches are inside)
        cv_update(x, p, z, 0.04 * eye, dt, 0.09)
        for spread in (False, True):
            imm_update(xs, ps, mu, trans, p, z, 0.04 * eye, dt, 0.002, 0.09, np.zeros((2, 2)), np.zeros((2, 2)),
                       0.5, spread, 1.0)
