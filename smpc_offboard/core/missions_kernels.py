"""The mission reference's per-step arithmetic (missions.py), compiled (numba).

Each control step samples the timed path at the horizon's stages, projects the vehicle onto
it and shortens the references' cross-track offsets (controller.py): some thirty small numpy
calls, a tenth of the step. These kernels do the same IEEE operations in the same order as
that numpy (no fast-math), including numpy's einsum order for the rows of three,
(x0 y0 + x2 y2) + x1 y1 (its two-lane sum under the tools' AVX2 code); tests/test_missions.py
holds them to the numpy forms, and `python -m tools.digests check` holds the flights.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _dot3(x: np.ndarray, y: np.ndarray) -> float:
    """np.einsum('ij,ij->i') of one row of three, in einsum's order."""
    return (x[0] * y[0] + x[2] * y[2]) + x[1] * y[1]


@njit(cache=True)
def sample(tau_in: np.ndarray, times: np.ndarray, duration_s: float, points: np.ndarray, seg_dt: np.ndarray,
           seg_d: np.ndarray, seg_vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mission.sample: positions, velocities and accelerations (K, 3) at progress times tau
    (clipped to the mission), linear along each segment; velocity 0 at the end; the
    acceleration the velocity's forward difference (0 where the clock is held), held at the
    last stage and bounded at 3 m/s^2."""
    k_n = tau_in.shape[0]
    tau = np.empty(k_n)
    for k in range(k_n):
        t = tau_in[k] if tau_in[k] >= 0.0 else 0.0          # np.maximum's choice, then np.minimum's
        tau[k] = t if t <= duration_s else duration_s
    idx = np.minimum(np.searchsorted(times, tau, side="right") - 1, times.shape[0] - 2)
    pos = np.empty((k_n, 3))
    vel = np.empty((k_n, 3))
    for k in range(k_n):
        i = idx[k]
        frac = (tau[k] - times[i]) / seg_dt[i]
        end = tau[k] >= duration_s - 1e-9
        for j in range(3):
            pos[k, j] = points[i, j] + frac * seg_d[i, j]
            vel[k, j] = 0.0 if end else seg_vel[i, j]
    acc = np.zeros((k_n, 3))
    if k_n > 1:
        for k in range(k_n - 1):
            dtau = tau[k + 1] - tau[k]
            inv = 1.0 / dtau if dtau > 1e-9 else 0.0        # a held clock: 0
            for j in range(3):
                acc[k, j] = (vel[k + 1, j] - vel[k, j]) * inv
        acc[k_n - 1] = acc[k_n - 2]
    for k in range(k_n):
        for j in range(3):
            a = acc[k, j] if acc[k, j] >= -3.0 else -3.0
            acc[k, j] = a if a <= 3.0 else 3.0
    return pos, vel, acc


@njit(cache=True)
def project(p: np.ndarray, points: np.ndarray, seg_d: np.ndarray, seg_dd: np.ndarray, times: np.ndarray,
            lo: int, hi: int) -> float:
    """Mission.project on the segments lo .. hi - 2: the progress time of the point of those
    segments nearest p (the first nearest)."""
    best, best_d2, best_f = -1, np.inf, 0.0
    rel = np.empty(3)
    off = np.empty(3)
    for s in range(lo, hi - 1):
        for j in range(3):
            rel[j] = p[j] - points[s, j]
        f = _dot3(rel, seg_d[s]) / max(seg_dd[s], 1e-12)
        f = f if f >= 0.0 else 0.0
        f = f if f <= 1.0 else 1.0
        for j in range(3):
            off[j] = (points[s, j] + f * seg_d[s, j]) - p[j]
        d2 = _dot3(off, off)
        if d2 < best_d2:
            best, best_d2, best_f = s, d2, f
    t0, t1 = times[best], times[best + 1]
    return t0 + best_f * (t1 - t0)


@njit(cache=True)
def clamp_cross_track(rel: np.ndarray, vel: np.ndarray, limit_m: float) -> np.ndarray:
    """The stage references rel (K, 3, from the vehicle) with their horizontal component across
    the reference's direction of travel (vel's) shortened to limit_m; stages at rest kept."""
    out = rel.copy()
    for k in range(rel.shape[0]):
        speed = np.hypot(vel[k, 0], vel[k, 1])
        if not speed > 1e-6:
            continue
        ux, uy = vel[k, 0] / speed, vel[k, 1] / speed
        along = rel[k, 0] * ux + rel[k, 1] * uy
        cx, cy = rel[k, 0] - along * ux, rel[k, 1] - along * uy
        n = np.hypot(cx, cy)
        if n > limit_m:
            f = 1.0 - limit_m / n
            out[k, 0] = rel[k, 0] - cx * f
            out[k, 1] = rel[k, 1] - cy * f
    return out


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels with the controller's argument types."""
    times = np.array([0.0, 1.0, 2.0])
    pts = np.zeros((3, 3))
    segs = np.ones((2, 3))
    sample(np.array([0.5, 1.5]), times, 2.0, pts, np.ones(2), segs, segs)
    p = np.ones(3)
    p.setflags(write=False)  # the vehicle's position is read-only (types.VehicleState)
    project(p, pts, segs, np.ones(2), times, 0, 3)
    clamp_cross_track(np.ones((2, 3)), np.ones((2, 3)), 1.0)
