"""The reference's per-step arithmetic in one compiled call (numba): core.missions' numpy, fused.

`stage_reference` is Mission.project (the vehicle's progress on the path near the last one),
the progress's advance and clamp (reference.MissionReference), Mission.sample at the stages
and clamp_cross_track. The numpy forms are the specification (tests/test_reference_kernel.py
holds this to them, within rounding); it exists because the reference is made every control
step, where some thirty small numpy calls were a fifth of the step.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _project(p: np.ndarray, points: np.ndarray, seg_d: np.ndarray, seg_dd: np.ndarray, times: np.ndarray,
             lo: int, hi: int) -> float:
    """Mission.project over the segments lo .. hi - 2."""
    best, best_d2, best_f = lo, np.inf, 0.0
    for s in range(lo, hi - 1):
        f = ((p[0] - points[s, 0]) * seg_d[s, 0] + (p[1] - points[s, 1]) * seg_d[s, 1]
             + (p[2] - points[s, 2]) * seg_d[s, 2]) / max(seg_dd[s], 1e-12)
        f = min(max(f, 0.0), 1.0)
        d2 = 0.0
        for j in range(3):
            o = points[s, j] + f * seg_d[s, j] - p[j]
            d2 += o * o
        if d2 < best_d2:
            best, best_d2, best_f = s, d2, f
    return times[best] + best_f * (times[best + 1] - times[best])


@njit(cache=True)
def stage_reference(p0: np.ndarray, progress: float, have_progress: bool, lo: int, hi: int, dt_tick: float,
                    scale: float, lead_s: float, times: np.ndarray, points: np.ndarray, seg_dt: np.ndarray,
                    seg_d: np.ndarray, seg_vel: np.ndarray, seg_dd: np.ndarray, stage_t: np.ndarray,
                    cross_track_max_m: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(progress, positions, velocities, accelerations, positions relative to the vehicle and
    cross-track clamped) at the stages; [lo, hi) the segments the projection searches."""
    duration = times[-1]
    projected = _project(p0, points, seg_d, seg_dd, times, lo, hi) if hi - 1 > lo else min(max(progress, 0.0),
                                                                                           duration)
    tau = progress + dt_tick * scale if have_progress else projected
    tau = min(max(tau, projected - lead_s), projected + max(lead_s * scale, 0.05))
    n = stage_t.shape[0]
    pos, vel, acc, rel = np.empty((n, 3)), np.empty((n, 3)), np.zeros((n, 3)), np.empty((n, 3))
    ts = np.empty(n)
    for k in range(n):
        t = min(max(tau + stage_t[k] * scale, 0.0), duration)
        ts[k] = t
        i = min(np.searchsorted(times, t, side="right") - 1, times.shape[0] - 2)
        frac = (t - times[i]) / seg_dt[i]
        end = t >= duration - 1e-9
        for j in range(3):
            pos[k, j] = points[i, j] + frac * seg_d[i, j]
            vel[k, j] = 0.0 if end else seg_vel[i, j]
    for k in range(n - 1):
        dtau = ts[k + 1] - ts[k]
        for j in range(3):
            acc[k, j] = (vel[k + 1, j] - vel[k, j]) / dtau if dtau > 1e-9 else 0.0
    if n > 1:
        acc[n - 1] = acc[n - 2]
    for k in range(n):
        for j in range(3):
            acc[k, j] = min(max(acc[k, j], -3.0), 3.0) * scale * scale
            vel[k, j] *= scale
            rel[k, j] = pos[k, j] - p0[j]
        speed = np.hypot(vel[k, 0], vel[k, 1])
        if cross_track_max_m > 0.0 and speed > 1e-6:
            ux, uy = vel[k, 0] / speed, vel[k, 1] / speed
            along = rel[k, 0] * ux + rel[k, 1] * uy
            cx, cy = rel[k, 0] - along * ux, rel[k, 1] - along * uy
            c = np.hypot(cx, cy)
            if c > cross_track_max_m:
                f = 1.0 - cross_track_max_m / c
                rel[k, 0] -= cx * f
                rel[k, 1] -= cy * f
    return tau, pos, vel, acc, rel


def warm_up() -> None:
    """Compile (or load from numba's cache) with the controller's argument types."""
    times, pts = np.array([0.0, 1.0, 2.0]), np.zeros((3, 3))
    segs = np.ones((2, 3))
    p0 = np.ones(3)
    p0.setflags(write=False)  # the vehicle's position is read-only (contracts.types.VehicleState)
    stage_reference(p0, 0.0, False, 0, 3, 0.0, 1.0, 1.0, times, pts, np.ones(2), segs, segs, np.ones(2),
                    np.array([0.0, 0.1]), 1.0)
