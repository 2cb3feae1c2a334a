"""Missions: the reference over the horizon as a timed path in world ENU.

Every mission kind (line, polynomial, helix, waypoints) becomes a densely sampled polyline
with a time stamp per sample: take-off straight up from the start to the path's first
height, a transfer to the path's start if needed, the path at cruise speed, then hold at
the goal. The controller advances a progress time along it (never running away while the
vehicle detours) and samples positions, velocities and accelerations for each stage.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from smpc_offboard.contracts.scenario import MissionSpec

F64 = NDArray[np.float64]
_SAMPLE_M = 0.25


def _path_points(spec: MissionSpec) -> F64:
    """The mission's own path (without take-off), finely sampled."""
    if spec.kind in ("line", "waypoints"):
        return np.asarray(spec.waypoints_enu_m, dtype=float)
    s = np.linspace(0.0, 1.0, 2001)
    if spec.kind == "polynomial":
        cols = [np.polynomial.polynomial.polyval(s, np.asarray(c, float))
                for c in (spec.poly_x, spec.poly_y, spec.poly_z)]
        return np.stack(cols, axis=1)
    # helix
    ang = spec.helix_start_angle_rad + 2 * np.pi * spec.helix_turns * s
    c = np.asarray(spec.helix_center_enu_m, float)
    return np.stack([c[0] + spec.helix_radius_m * np.cos(ang),
                     c[1] + spec.helix_radius_m * np.sin(ang),
                     c[2] + spec.helix_climb_per_turn_m * spec.helix_turns * s], axis=1)


def _resample(points: F64, step: float) -> F64:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points = points[keep]
    if len(points) < 2:
        return points
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    si = np.linspace(0.0, s[-1], n)
    # keep the corners exactly (waypoint missions)
    si = np.unique(np.concatenate([si, s]))
    return np.stack([np.interp(si, s, points[:, i]) for i in range(3)], axis=1)


@dataclass(frozen=True)
class Reference:
    """Reference samples for K stages: positions, velocities, accelerations (K, 3), yaw."""

    pos_enu_m: F64
    vel_enu_m_s: F64
    acc_enu_m_s2: F64


class TimedPath:
    """A polyline with a time stamp per point: sampled at progress times, projected onto.
    Pure: time is what the caller passes in."""

    def __init__(self, points: F64, times: F64) -> None:
        self.points = np.asarray(points, dtype=float)
        self.times = np.asarray(times, dtype=float)
        if len(self.points) < 2 or len(self.times) != len(self.points):
            raise ValueError("a timed path needs two or more points, one time each")
        self.duration_s = float(self.times[-1])
        # horizontal direction of travel per segment, vertical legs taking the next one's
        d = np.diff(self.points[:, :2], axis=0)
        n = np.linalg.norm(d, axis=1)
        dirs = np.zeros_like(d)
        nxt = np.array([1.0, 0.0])
        goal_dir = self.points[-1, :2] - self.points[0, :2]
        if np.linalg.norm(goal_dir) > 1e-6:
            nxt = goal_dir / np.linalg.norm(goal_dir)
        for i in range(len(d) - 1, -1, -1):
            if n[i] > 1e-9:
                nxt = d[i] / n[i]
            dirs[i] = nxt
        self._dirs = dirs
        # per segment, for sampling and projecting
        self.seg_dt = np.maximum(np.diff(self.times), 1e-12)
        self.seg_d = np.diff(self.points, axis=0)
        self.seg_vel = self.seg_d / self.seg_dt[:, None]
        self.seg_dd = np.einsum("ij,ij->i", self.seg_d, self.seg_d)
        self._times_list = self.times.tolist()  # bisect on scalars: a tick-rate lookup

    @classmethod
    def at_speed(cls, points: F64, speed_m_s: float, step_m: float = _SAMPLE_M) -> TimedPath:
        """The polyline resampled every step_m (its corners kept), flown at speed_m_s."""
        pts = _resample(np.asarray(points, dtype=float), step_m)
        if len(pts) < 2:
            pts = np.vstack([pts[:1], pts[:1] + [1e-6, 0.0, 0.0]])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        return cls(pts, np.concatenate([[0.0], np.cumsum(seg / speed_m_s)]))

    def sample(self, tau: F64) -> Reference:
        """Positions, velocities and accelerations at progress times tau (K,), clipped to the
        mission: linear along each segment, velocity 0 at the end, the acceleration the
        velocity's forward difference (0 where the clock is held), held at the last stage and
        bounded at 3 m/s^2."""
        t = np.clip(np.asarray(tau, dtype=float), 0.0, self.duration_s)
        i = np.minimum(np.searchsorted(self.times, t, side="right") - 1, len(self.times) - 2)
        frac = (t - self.times[i]) / self.seg_dt[i]
        pos = self.points[i] + frac[:, None] * self.seg_d[i]
        vel = np.where((t >= self.duration_s - 1e-9)[:, None], 0.0, self.seg_vel[i])
        acc = np.zeros_like(vel)
        if len(t) > 1:
            dtau = np.diff(t)
            held = dtau <= 1e-9
            acc[:-1] = np.diff(vel, axis=0) / np.where(held, 1.0, dtau)[:, None]
            acc[:-1][held] = 0.0
            acc[-1] = acc[-2]
        return Reference(pos, vel, np.clip(acc, -3.0, 3.0))

    def project(self, pos_enu_m: ArrayLike, tau_hint: float, window_s: tuple[float, float] = (
            -3.0, 6.0)) -> float:
        """Progress time of the path point nearest the position, among the segments within
        window_s of tau_hint (the first of equals)."""
        p = np.asarray(pos_enu_m, dtype=float)
        lo, hi = self.projection_window(tau_hint, window_s)
        if hi - 1 <= lo:
            return min(max(float(tau_hint), 0.0), self.duration_s)
        start, d = self.points[lo:hi - 1], self.seg_d[lo:hi - 1]
        f = np.clip(np.einsum("ij,ij->i", p - start, d) / np.maximum(self.seg_dd[lo:hi - 1], 1e-12), 0.0, 1.0)
        off = start + f[:, None] * d - p
        best = int(np.argmin(np.einsum("ij,ij->i", off, off)))
        t0, t1 = self.times[lo + best], self.times[lo + best + 1]
        return float(t0 + f[best] * (t1 - t0))

    def projection_window(self, tau_hint: float, window_s: tuple[float, float] = (-3.0, 6.0)) -> tuple[int, int]:
        """The points [lo, hi) whose segments `project` searches: those within window_s of tau_hint."""
        lo = bisect.bisect_left(self._times_list, tau_hint + window_s[0])
        hi = min(max(lo + 2, bisect.bisect_left(self._times_list, tau_hint + window_s[1]) + 1), len(self.times))
        return lo, hi

    def direction_xy(self, tau: float) -> F64:
        """Unit horizontal direction of travel at tau (vertical legs look ahead to the next)."""
        i = min(max(bisect.bisect_right(self._times_list, tau) - 1, 0), len(self._dirs) - 1)
        return self._dirs[i].copy()


class Mission(TimedPath):
    """A mission as a timed path in world ENU: take-off straight up from the start to the path's
    first height, a transfer to the path's start if needed, the path at cruise speed."""

    def __init__(self, spec: MissionSpec, start_enu_m: ArrayLike) -> None:
        self.spec = spec
        start = np.asarray(start_enu_m, dtype=float)
        path = _path_points(spec)
        first = path[0]
        pre = [start, np.array([start[0], start[1], first[2]])]
        if np.linalg.norm(first[:2] - start[:2]) > 1e-6:
            pre.append(first)
        # time stamps: take-off legs at take-off speed, the path at cruise speed
        pts_pre = _resample(np.asarray(pre), _SAMPLE_M)
        pts_path = _resample(path, _SAMPLE_M)
        all_pts = np.concatenate([pts_pre, pts_path[1:]]) if len(pts_pre) > 1 else pts_path
        n_pre = len(pts_pre) if len(pts_pre) > 1 else 1
        seg = np.linalg.norm(np.diff(all_pts, axis=0), axis=1)
        speeds = np.where(np.arange(len(seg)) < n_pre - 1, spec.takeoff_speed_m_s, spec.speed_m_s)
        super().__init__(all_pts, np.concatenate([[0.0], np.cumsum(seg / speeds)]))
        self.takeoff_end_s = float(self.times[n_pre - 1])
        self.goal_enu_m = all_pts[-1].copy()
        # the mission's own corners (its waypoints after the take-off), with their times
        corner = np.isin(np.arange(len(all_pts)), n_pre - 1 + _corner_indices(pts_path, path))
        self.waypoint_times_s = self.times[corner]
        self.waypoints_enu_m = all_pts[corner]

    def at_goal(self, pos_enu_m: ArrayLike) -> bool:
        return bool(np.linalg.norm(np.asarray(pos_enu_m) - self.goal_enu_m) <= self.spec.goal_tolerance_m)


def _corner_indices(resampled: F64, path: F64) -> NDArray[np.int64]:
    """Where the path's own points lie in its resampled polyline (a line's two, a polygon's
    vertices; a sampled curve's every point)."""
    idx = [int(np.argmin(np.einsum("ij,ij->i", resampled - p, resampled - p))) for p in path]
    return np.unique(np.asarray(idx, dtype=np.int64))


def clamp_cross_track(rel_m: F64, vel_m_s: F64, limit_m: float) -> F64:
    """Stage references relative to the vehicle (K, 3) with their horizontal component across
    the reference's direction of travel (vel's) shortened to limit_m: a detour's way back is
    pulled by at most this, not by the whole detour. Stages at rest are kept."""
    speed = np.hypot(vel_m_s[:, 0], vel_m_s[:, 1])
    moving = speed > 1e-6
    u = vel_m_s[:, :2] / np.where(moving, speed, 1.0)[:, None]
    along = np.einsum("ij,ij->i", rel_m[:, :2], u)
    cross = rel_m[:, :2] - along[:, None] * u
    n = np.hypot(cross[:, 0], cross[:, 1])
    f = np.where(moving & (n > limit_m), 1.0 - limit_m / np.where(n > 0.0, n, 1.0), 0.0)
    out = np.array(rel_m, dtype=float)
    out[:, :2] -= cross * f[:, None]
    return out
