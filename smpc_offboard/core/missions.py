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
from smpc_offboard.core import missions_kernels as mk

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


class Mission:
    """A timed reference path. Pure: time is what the caller passes in."""

    def __init__(self, spec: MissionSpec, start_enu_m: ArrayLike) -> None:
        self.spec = spec
        start = np.asarray(start_enu_m, dtype=float)
        path = _path_points(spec)
        first = path[0]
        climb_to = np.array([start[0], start[1], first[2]])
        pre = [start, climb_to]
        if np.linalg.norm(first[:2] - start[:2]) > 1e-6:
            pre.append(first)
        pre_arr = np.asarray(pre)
        # time stamps: take-off legs at take-off speed, the path at cruise speed
        pts_pre = _resample(pre_arr, _SAMPLE_M)
        pts_path = _resample(path, _SAMPLE_M)
        all_pts = np.concatenate([pts_pre, pts_path[1:]]) if len(pts_pre) > 1 else pts_path
        n_pre = len(pts_pre) if len(pts_pre) > 1 else 1
        seg = np.linalg.norm(np.diff(all_pts, axis=0), axis=1)
        speeds = np.where(np.arange(len(seg)) < n_pre - 1, spec.takeoff_speed_m_s, spec.speed_m_s)
        self.points = all_pts
        self.times = np.concatenate([[0.0], np.cumsum(seg / speeds)])
        self.takeoff_end_s = float(self.times[n_pre - 1])
        self.duration_s = float(self.times[-1])
        self.goal_enu_m = all_pts[-1].copy()
        # horizontal direction of travel per segment, vertical legs taking the next one's
        d = np.diff(all_pts[:, :2], axis=0)
        n = np.linalg.norm(d, axis=1)
        dirs = np.zeros_like(d)
        nxt = np.array([1.0, 0.0])
        goal_dir = all_pts[-1, :2] - all_pts[0, :2]
        if np.linalg.norm(goal_dir) > 1e-6:
            nxt = goal_dir / np.linalg.norm(goal_dir)
        for i in range(len(d) - 1, -1, -1):
            if n[i] > 1e-9:
                nxt = d[i] / n[i]
            dirs[i] = nxt
        self._dirs = dirs
        # per segment, for sampling without np.interp's per-axis passes
        self._seg_dt = np.maximum(np.diff(self.times), 1e-12)
        self._seg_d = np.diff(all_pts, axis=0)
        self._seg_vel = self._seg_d / self._seg_dt[:, None]
        self._seg_dd = np.einsum("ij,ij->i", self._seg_d, self._seg_d)
        self._times_list = self.times.tolist()  # bisect on scalars: a tick-rate lookup

    def sample(self, tau: F64) -> Reference:
        """Positions, velocities and accelerations at progress times tau (K,) (compiled:
        missions_kernels.sample)."""
        pos, vel, acc = mk.sample(np.ascontiguousarray(tau, dtype=float), self.times, self.duration_s, self.points,
                                  self._seg_dt, self._seg_d, self._seg_vel)
        return Reference(pos, vel, acc)

    def project(self, pos_enu_m: ArrayLike, tau_hint: float, window_s: tuple[float, float] = (
            -3.0, 6.0)) -> float:
        """Progress time of the path point nearest the position, near tau_hint."""
        p = np.asarray(pos_enu_m, dtype=float)
        lo = bisect.bisect_left(self._times_list, tau_hint + window_s[0])
        hi = max(lo + 2, bisect.bisect_left(self._times_list, tau_hint + window_s[1]) + 1)
        hi = min(hi, len(self.times))
        if hi - 1 <= lo:
            return min(max(float(tau_hint), 0.0), self.duration_s)
        return float(mk.project(p, self.points, self._seg_d, self._seg_dd, self.times, lo, hi))

    def direction_xy(self, tau: float) -> F64:
        """Unit horizontal direction of travel at tau (vertical legs look ahead to the next)."""
        i = min(max(bisect.bisect_right(self._times_list, tau) - 1, 0), len(self._dirs) - 1)
        return self._dirs[i].copy()

    def at_goal(self, pos_enu_m: ArrayLike) -> bool:
        return bool(np.linalg.norm(np.asarray(pos_enu_m) - self.goal_enu_m) <= self.spec.goal_tolerance_m)
