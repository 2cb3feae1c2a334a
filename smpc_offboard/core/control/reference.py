"""The mission's reference over the horizon (the paper's varying set point) and integral action.

`MissionReference.step` advances the progress along the mission (in time, never further than
`lead_s` from the vehicle's projection on the path, so it does not run away while the vehicle
detours), samples the stages, holds the yaw at the direction of travel (rate limited) and
clamps each stage's cross-track pull. With a guide path (guide.py) to follow, the stages are
sampled along the guide instead, with a progress of its own; the mission's progress goes on
as before and is what the step reports (the goal and the no-progress hold read it).
`IntegralAction` is eq. (8)'s integrators, frozen while the vehicle is held off the
reference (by an obstacle, or far from it) or on the ground.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.types import ObstaclePrediction
from smpc_offboard.core import frames
from smpc_offboard.core.control import reference_kernel
from smpc_offboard.core.control.config import ReferenceConfig
from smpc_offboard.core.control.guide import GuidePath
from smpc_offboard.core.missions import Mission, TimedPath

F64 = NDArray[np.float64]


def clamp(x: float, lo: float, hi: float) -> float:
    """One float into [lo, hi]; NaN goes to lo, never through."""
    return lo if not x >= lo else (hi if x > hi else x)


@dataclass(frozen=True)
class StageReference:
    """The reference of one step over stages 0..N."""

    progress_s: float
    yaw_enu_rad: float
    pos_enu_m: F64        # (N+1, 3) world
    pos_rel_m: F64        # (N+1, 3) relative to the vehicle, cross-track clamped: what the QP tracks
    vel_enu_m_s: F64      # (N+1, 3)
    acc_enu_m_s2: F64     # (N+1, 3)
    direction_xy: F64     # (2,) unit, the mission's direction of travel at the progress


class MissionReference:
    """Progress and yaw along a mission, or a guide path; state: the progresses, the guide
    followed and the yaw held."""

    def __init__(self, cfg: ReferenceConfig, mission: Mission, stage_t_s: F64) -> None:
        self.cfg, self.mission, self.stage_t_s = cfg, mission, stage_t_s
        self.progress_s: float | None = None
        self.yaw_enu_rad: float | None = None
        self.guide: GuidePath | None = None
        self.guide_progress_s: float | None = None
        self.last_ref_enu_m: F64 | None = None   # the last step's stage-0 reference: where a new guide takes over

    def reset(self) -> None:
        self.progress_s = self.yaw_enu_rad = self.guide_progress_s = self.last_ref_enu_m = None
        self.guide = None

    def follow(self, guide: GuidePath | None) -> None:
        """Follow this guide from the next step (None, or one on the mission's own path: the mission)."""
        if guide is None or not (guide.detour or guide.blocked):
            self.guide = self.guide_progress_s = None
            return
        # the new guide takes over where the reference is, keeping its lead over the vehicle
        r0 = self.last_ref_enu_m
        self.guide = guide
        self.guide_progress_s = None if r0 is None else guide.path.project(r0, 0.0, (-1.0, 10.0))

    @property
    def guide_state(self) -> str:
        """"" (the mission), "detour", "blocked: why" (held where it is), or "covered: id" once
        the reference waits at the free point nearest a covered goal."""
        g = self.guide
        if g is None:
            return ""
        if g.blocked:
            return f"blocked: {g.blocked}"
        arrived = self.guide_progress_s is not None and self.guide_progress_s >= g.path.duration_s - 1e-6
        return f"covered: {g.covered}" if g.covered and arrived else "detour"

    def step(self, p0: F64, dt_tick: float, speed_scale: float) -> StageReference:
        """speed_scale in [0, 1] slows the mission's clock (0: stop where the reference is)."""
        m, g = self.mission, self.guide
        if g is not None and self.progress_s is not None and self.progress_s >= g.end_progress_s - 1e-6 \
                and not (g.blocked or g.covered):
            self.follow(None)   # past the guide's end on the mission: the mission again
            g = None
        if g is None:
            tau, pos, vel, acc, rel = self._along(m, self.progress_s, p0, dt_tick, speed_scale)
            self.progress_s, self.last_ref_enu_m = tau, pos[0]
            return StageReference(tau, self._yaw(m.direction_xy(tau), dt_tick), pos, rel, vel, acc,
                                  m.direction_xy(tau))
        tau_g, pos, vel, acc, rel = self._along(g.path, self.guide_progress_s, p0, dt_tick, speed_scale)
        self.guide_progress_s, self.last_ref_enu_m = tau_g, pos[0]
        # the mission's progress along the guide: its marks (the waypoints reached or passed by), never back
        marked = g.mission_progress(tau_g)
        if marked is None:
            marked, *_ = self._along(m, self.progress_s, p0, dt_tick, speed_scale)
        tau = max(marked, -math.inf if self.progress_s is None else self.progress_s)
        self.progress_s = tau
        direction = g.path.direction_xy(tau_g)
        return StageReference(tau, self._yaw(direction, dt_tick), pos, rel, vel, acc, direction)

    def _along(self, path: TimedPath, progress: float | None, p0: F64, dt_tick: float,
               speed_scale: float) -> tuple[float, F64, F64, F64, F64]:
        """Path.project, the advance, Path.sample and clamp_cross_track in one compiled call
        (reference_kernel)."""
        hint = 0.0 if progress is None else progress
        lo, hi = path.projection_window(hint)
        return reference_kernel.stage_reference(  # type: ignore[no-any-return]
            p0, hint, progress is not None, lo, hi, dt_tick, speed_scale, self.cfg.lead_s, path.times, path.points,
            path.seg_dt, path.seg_d, path.seg_vel, path.seg_dd, self.stage_t_s, self.cfg.cross_track_max_m)

    def _yaw(self, direction_xy: F64, dt_tick: float) -> float:
        cfg = self.cfg
        want = cfg.yaw_enu_rad if cfg.yaw_policy == "fixed" else math.atan2(direction_xy[1], direction_xy[0])
        if self.yaw_enu_rad is None:
            self.yaw_enu_rad = want
        else:
            step = cfg.yaw_rate_limit_rad_s * dt_tick
            self.yaw_enu_rad = frames.wrap_pi(self.yaw_enu_rad + clamp(frames.wrap_pi(want - self.yaw_enu_rad),
                                                                         -step, step))
        return self.yaw_enu_rad


class IntegralAction:
    """Eq. (8): i_{k+1} = i_k + dt (p_k - r_k), clamped; frozen while held off the reference."""

    def __init__(self, cfg: ReferenceConfig) -> None:
        self.cfg = cfg
        self.integral: F64 = np.zeros(3)

    def reset(self) -> None:
        self.integral = np.zeros(3)

    def update(self, err_m: F64, dt_s: float, airborne: bool, held: bool) -> bool:
        """Integrate the error now (the vehicle less the stage-0 reference) unless frozen; whether frozen."""
        cfg = self.cfg
        frozen = (not airborne) or held or math.sqrt(float(err_m @ err_m)) > cfg.integral_freeze_distance_m
        if not frozen:
            self.integral = np.clip(self.integral + dt_s * err_m, -cfg.integral_limit, cfg.integral_limit)
        return frozen


def near_speed_scale(within_s: float, floor: float, p0_enu_m: F64, vel_enu_m_s: F64,
                     predictions: Sequence[ObstaclePrediction], r_safe_m: float) -> float:
    """The share of the mission's speed to fly now: 1, or less where the nearest obstacle's edge
    (beyond r_safe and one sigma of its mean now) is within `within_s` at the vehicle's
    horizontal speed, down to `floor`: time traded for risk near what may move."""
    if within_s <= 0.0 or not predictions:
        return 1.0
    mean = np.array([p.means_enu_m[0] for p in predictions])
    c = np.array([p.covs_enu_m2[0] for p in predictions])
    a, b, d = c[:, 0, 0], c[:, 0, 1], c[:, 1, 1]
    top = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)     # each 2x2's largest eigenvalue
    radius = np.array([p.radius_m for p in predictions])
    clear = float(np.min(np.hypot(*(p0_enu_m[:2] - mean).T) - radius - r_safe_m - np.sqrt(np.maximum(top, 0.0))))
    reach = max(float(np.hypot(vel_enu_m_s[0], vel_enu_m_s[1])), 0.5) * within_s
    return float(min(1.0, max(floor, clear / reach)))
