"""Generated worlds: seeded waypoint missions among obstacles of every motion the scenario
format offers (issue 27's random worlds).

    python -m tools.worlds --seed N [--count K] [--out DIR] [--set KNOB=VALUE ...]

writes K scenario TOML files (seeds N .. N+K-1) that `load_scenario` reads;
`generate(seed, **knobs) -> Scenario` makes one in-process, `generate_world` with the role of
each obstacle. The same seed and knobs give the same world, bit for bit.

A world: a waypoint mission of `legs` legs of `leg_length_m` at `speed_m_s`, at
`altitude_m`, turning `turn_deg` at each corner; `obstacles` cylinders of `radius_m`, each
with a motion drawn from `motion_mix` (gaussian redraws with a covariance whose eigenvalues
lie in `covariance_m2`, random walks within `walk_offset_m` of their centre, constant
velocity at `cv_speed_m_s`, static). Their roles, in this order:
- `corner`: an interior waypoint falls inside the obstacle (each with probability
  `waypoint_inside_probability`; a constant-velocity one crosses it when the drone gets there);
- `goal-crossing`: a constant-velocity obstacle crosses the goal when the drone gets there
  (probability `goal_crossing_probability`, 0 by default: the only role that leaves the goal
  covered, and the description says so);
- `pair`: two obstacles straddle the path with a gap of `gap_width_m` between their edges
  (probability `pair_probability` per remaining slot; never constant-velocity);
- `crossing`: a constant-velocity obstacle whose path crosses the mission's where the drone
  gets there (probability `crossing_probability` per constant-velocity obstacle);
- `near`: anywhere along the path, its edge at most `lateral_m` beyond it.
The start and the goal are kept clear of every obstacle's reach (`reach`: its radius plus
its motion's extent over the flight's time limit) by `clear_margin_m`. A placement that
breaks that is drawn again (its motion kept, its size redrawn every 20 tries; a mission
whose obstacles cannot be placed in ten tries is drawn again): so small obstacles and
missions of two or three legs are somewhat more frequent than uniform draws would make
them (over 500 worlds: one leg in 23 % instead of 33 %, the mean radius 3.8 m instead of
4). The scenario's description lists what each obstacle is.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.scenario import (
    DetectorSpec,
    EnvironmentSpec,
    MissionSpec,
    ObstacleSpec,
    Scenario,
    ScenarioInfo,
    VehicleSpec,
)
from smpc_offboard.contracts.tomlconf import ConfigError, parse_override, to_data

F64 = NDArray[np.float64]
Range = tuple[float, float]
MOTIONS = ("gaussian", "random_walk", "constant_velocity", "static")
ARRIVAL_LAG_S = 1.0     # the simulated vehicle reaches a path point this long after its reference
_ATTEMPTS = 200          # draws of one obstacle before its slot falls back to a plain `near` one


@dataclass(frozen=True)
class Knobs:
    """What a generated world may be: ranges are (low, high), drawn uniformly."""

    legs: tuple[int, int] = (1, 3)
    leg_length_m: Range = (6.0, 14.0)
    speed_m_s: Range = (2.0, 4.0)
    altitude_m: Range = (5.0, 8.0)
    turn_deg: Range = (30.0, 150.0)           # the heading's change at a corner (either side)
    obstacles: tuple[int, int] = (4, 10)
    radius_m: Range = (2.0, 6.0)
    covariance_m2: Range = (0.25, 2.0)        # gaussian: the covariance's eigenvalues
    motion_mix: tuple[float, float, float, float] = (0.4, 0.2, 0.2, 0.2)   # weights of MOTIONS
    cv_speed_m_s: Range = (0.2, 1.0)
    cv_accel_noise_m_s2: float = 0.0          # constant velocity: 0 keeps its reach a tube of its radius
    walk_offset_m: Range = (0.5, 2.5)         # random walk: max_offset_m
    walk_diffusion_m2_s: Range = (0.05, 0.5)
    lateral_m: float = 3.0                    # near: the edge at most this beyond the path
    pair_probability: float = 0.2
    gap_width_m: Range = (1.5, 4.0)
    waypoint_inside_probability: float = 0.3
    crossing_probability: float = 0.5
    goal_crossing_probability: float = 0.0
    clear_margin_m: float = 1.5               # start and goal clear of every reach by this (r_safe + tolerance)
    gaussian_reach_sigmas: float = 3.5        # a gaussian's extent: this many sigmas of its widest axis

    def __post_init__(self) -> None:
        probs = []
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and f.name != "motion_mix" and not (0 <= v[0] <= v[1]):
                probs.append((f.name, f"must be (low, high) with 0 <= low <= high, got {list(v)}"))
        if self.legs[0] < 1 or self.obstacles[0] < 0:
            probs.append(("legs", "at least 1 leg and 0 obstacles"))
        if len(self.motion_mix) != 4 or min(self.motion_mix) < 0 or sum(self.motion_mix) <= 0:
            probs.append(("motion_mix", f"4 non-negative weights ({', '.join(MOTIONS)}), got {list(self.motion_mix)}"))
        for name in ("pair_probability", "waypoint_inside_probability", "crossing_probability",
                     "goal_crossing_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                probs.append((name, "must be a probability"))
        if self.speed_m_s[0] <= 0 or self.radius_m[0] <= 0 or self.leg_length_m[0] <= 0:
            probs.append(("speed_m_s", "speeds, radii and leg lengths must be > 0"))
        if probs:
            raise ConfigError(probs)


@dataclass(frozen=True)
class Role:
    """What one generated obstacle is for (the description's entry)."""

    obstacle_id: str
    kind: str                 # corner | goal-crossing | pair | crossing | near
    leg: int = 0              # the leg it is on (1-based), or the waypoint it covers (corner)
    partner: str = ""         # pair: the other obstacle
    gap_m: float = 0.0        # pair: the gap between the two edges
    time_s: float = 0.0       # crossing, corner (constant velocity), goal-crossing: when it crosses

    def text(self, o: ObstacleSpec) -> str:
        motion = o.motion + (f" {math.hypot(*o.velocity_enu_m_s):.2f} m/s" if o.motion == "constant_velocity" else "")
        what = {"corner": f"covers waypoint {self.leg}", "goal-crossing": f"crosses the goal at {self.time_s:.1f} s",
                "pair": f"pair with {self.partner} (gap {self.gap_m:.2f} m) on leg {self.leg}",
                "crossing": f"crosses leg {self.leg} at {self.time_s:.1f} s", "near": f"near leg {self.leg}"}[self.kind]
        return f"{o.id} {motion} r {o.radius_m:.2f} m {what}"


@dataclass(frozen=True)
class World:
    seed: int
    scenario: Scenario
    roles: tuple[Role, ...]

    @property
    def goal_clear(self) -> bool:
        return not any(r.kind == "goal-crossing" for r in self.roles)


# --- geometry --------------------------------------------------------------------------------
def nominal_time_s(sc: Scenario) -> float:
    """The mission's nominal time: the climb at the take-off speed, then the path's length at
    the mission's speed (what a flight without obstacles would take, less the goal's hold)."""
    m = sc.mission
    pts = np.asarray(m.waypoints_enu_m, float)
    climb = pts[0, 2] - sc.vehicle.start_enu_m[2]
    length = float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    return climb / m.takeoff_speed_m_s + length / m.speed_m_s


def time_limit_s(sc: Scenario) -> float:
    """The flight's simulated time limit: twice the mission's nominal time, plus 30 s."""
    return 2.0 * nominal_time_s(sc) + 30.0


def reach(o: ObstacleSpec, horizon_s: float, sigmas: float = 3.5) -> tuple[F64, F64, float]:
    """Where an obstacle can be within horizon_s: the segment (a, b) its centre may lie near
    and the radius about it (its own plus its motion's extent). Gaussian: `sigmas` standard
    deviations of its widest axis; random walk: max_offset_m; constant velocity: its path
    over the horizon, plus three standard deviations of the white-noise acceleration's drift
    at the horizon (sigma_a T^1.5 / sqrt 3); static: nothing."""
    c = np.asarray(o.center_enu_m, float)
    if o.motion == "gaussian":
        return c, c, o.radius_m + sigmas * math.sqrt(max(float(np.linalg.eigvalsh(np.asarray(o.covariance_m2))[-1]),
                                                        0.0))
    if o.motion == "random_walk":
        return c, c, o.radius_m + o.max_offset_m
    if o.motion == "constant_velocity":
        v = np.asarray(o.velocity_enu_m_s, float)
        drift = 3.0 * o.accel_noise_m_s2 * horizon_s ** 1.5 / math.sqrt(3.0)
        return c, c + v * horizon_s, o.radius_m + drift
    return c, c, o.radius_m


def segment_distance(p: F64, a: F64, b: F64) -> float:
    """The distance from p to the segment a-b (2-D; scalar arithmetic, a hot loop of the generator)."""
    px, py, ax, ay, bx, by = float(p[0]), float(p[1]), float(a[0]), float(a[1]), float(b[0]), float(b[1])
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    u = 0.0 if L2 <= 0 else min(max(((px - ax) * dx + (py - ay) * dy) / L2, 0.0), 1.0)
    return math.hypot(px - ax - u * dx, py - ay - u * dy)


def clear_of(p_xy: F64, o: ObstacleSpec, horizon_s: float, margin_m: float, sigmas: float = 3.5) -> bool:
    a, b, r = reach(o, horizon_s, sigmas)
    return segment_distance(np.asarray(p_xy, float), a, b) >= r + margin_m


class _Path:
    """The mission's horizontal polyline with its nominal times (the world's clock)."""

    def __init__(self, wps: F64, speed: float, takeoff_s: float) -> None:
        self.xy = wps[:, :2]
        self.seg = np.diff(self.xy, axis=0)
        self.len = np.linalg.norm(self.seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.len)])
        self.speed, self.t0 = speed, takeoff_s

    def at(self, s: float) -> tuple[F64, F64, int]:
        """The point at arc length s, the unit direction there and its leg (1-based)."""
        i = min(int(np.searchsorted(self.cum, s, side="right")) - 1, len(self.len) - 1)
        d = self.seg[i] / self.len[i]
        return self.xy[i] + d * (s - self.cum[i]), d, i + 1

    def time_at(self, s: float) -> float:
        return ARRIVAL_LAG_S + self.t0 + s / self.speed


# --- the generator ---------------------------------------------------------------------------
@dataclass(frozen=True)
class _Traits:
    """An obstacle's nature, drawn once: its motion and size; only its place is drawn again."""

    motion: str
    radius_m: float
    extent_m: float                 # the motion's reach beyond the radius (constant velocity: its drift)
    params: tuple[tuple[str, Any], ...] = ()
    speed_m_s: float = 0.0          # constant velocity


class _Draw:
    """The draws of one world (one numpy Generator, in a fixed order)."""

    def __init__(self, rng: np.random.Generator, k: Knobs, path: _Path, horizon_s: float,
                 start: F64, goal: F64) -> None:
        self.rng, self.k, self.path, self.horizon = rng, k, path, horizon_s
        self.start, self.goal = start, goal

    def u(self, r: Range) -> float:
        return float(self.rng.uniform(r[0], r[1]))

    def traits(self, allow_cv: bool = True, motion: str | None = None) -> _Traits:
        if motion is None:
            w = np.asarray(self.k.motion_mix, float)
            if not allow_cv:
                w[2] = 0.0
            motion = MOTIONS[int(self.rng.choice(4, p=w / w.sum()))] if w.sum() > 0 else "gaussian"
        r = self.u(self.k.radius_m)
        if motion == "gaussian":
            lam = np.array([self.u(self.k.covariance_m2), self.u(self.k.covariance_m2)])
            a = self.u((0.0, math.pi))
            rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
            c = rot @ np.diag(lam) @ rot.T
            cov = ((float(c[0, 0]), float(c[0, 1])), (float(c[0, 1]), float(c[1, 1])))
            ext = self.k.gaussian_reach_sigmas * math.sqrt(float(np.linalg.eigvalsh(np.asarray(cov))[-1]))
            return _Traits(motion, r, ext, (("covariance_m2", cov),))
        if motion == "random_walk":
            off = self.u(self.k.walk_offset_m)
            return _Traits(motion, r, off, (("max_offset_m", off),
                                            ("diffusion_m2_s", self.u(self.k.walk_diffusion_m2_s))))
        if motion == "constant_velocity":
            drift = 3.0 * self.k.cv_accel_noise_m_s2 * self.horizon ** 1.5 / math.sqrt(3.0)
            return _Traits(motion, r, drift, (("accel_noise_m_s2", self.k.cv_accel_noise_m_s2),),
                           self.u(self.k.cv_speed_m_s))
        return _Traits(motion, r, 0.0)

    def clear(self, tr: _Traits, centre: F64, vel: F64, goal_too: bool = True) -> bool:
        a, b = centre, centre + vel * self.horizon
        need = tr.radius_m + tr.extent_m + self.k.clear_margin_m
        return segment_distance(self.start, a, b) >= need and (
            not goal_too or segment_distance(self.goal, a, b) >= need)

    def place(self, draw_at: Callable[[_Traits], tuple[F64, F64]], allow_cv: bool = True,
              goal_too: bool = True, motion: str | None = None) -> tuple[ObstacleSpec, _Traits, F64] | None:
        """Draw traits, then places for them (draw_at: traits -> centre, velocity); every 20
        refused places a new size of the same motion. None: no place kept start and goal clear."""
        tr = self.traits(allow_cv, motion)
        for i in range(_ATTEMPTS):
            if i and i % 20 == 0:
                tr = self.traits(motion=tr.motion)
            centre, vel = draw_at(tr)
            if self.clear(tr, centre, vel, goal_too):
                return self.spec("", centre, tr, vel), tr, centre
        return None

    def spec(self, oid: str, centre: F64, tr: _Traits, vel: F64) -> ObstacleSpec:
        kw = dict(tr.params)
        if tr.motion == "constant_velocity":
            kw.update(velocity_enu_m_s=(float(vel[0]), float(vel[1])), max_speed_m_s=max(tr.speed_m_s, 1e-3))
        return ObstacleSpec(id=oid, center_enu_m=(float(centre[0]), float(centre[1])), radius_m=tr.radius_m,
                            motion=tr.motion, **kw)  # type: ignore[arg-type]

    def crossing_at(self, tr: _Traits, p: F64, t_cross: float, d: F64) -> tuple[F64, F64]:
        """Where a constant-velocity obstacle starts to be at p at t_cross, coming across the
        direction d (within 30 deg of its normal, from either side)."""
        ang = math.atan2(d[0], -d[1]) + self.u((-math.pi / 6, math.pi / 6)) + (math.pi if self.rng.random() < 0.5
                                                                               else 0.0)
        v = tr.speed_m_s * np.array([math.cos(ang), math.sin(ang)])
        return p - v * t_cross, v

    def near(self, oid: str) -> tuple[ObstacleSpec, Role]:
        crossing = [False]
        where: list[tuple[int, float]] = []

        def at(tr: _Traits) -> tuple[F64, F64]:
            s = self.u((0.0, float(self.path.cum[-1])))
            p, d, leg = self.path.at(s)
            where[:] = [(leg, self.path.time_at(s))]
            if tr.motion == "constant_velocity":
                if self.rng.random() < self.k.crossing_probability:
                    crossing[0] = True
                    return self.crossing_at(tr, p, self.path.time_at(s), d)
                crossing[0] = False
                ang = self.u((0.0, 2 * math.pi))
                vel = tr.speed_m_s * np.array([math.cos(ang), math.sin(ang)])
            else:
                vel = np.zeros(2)
            off = self.u((-(tr.radius_m + self.k.lateral_m), tr.radius_m + self.k.lateral_m))
            return p + off * np.array([-d[1], d[0]]), vel

        got = self.place(at)
        if got is None:
            raise _Retry
        leg, t = where[0]
        o = replace(got[0], id=oid)
        return o, (Role(oid, "crossing", leg, time_s=t) if crossing[0] else Role(oid, "near", leg))

    def corner(self, oid: str, wp: int) -> tuple[ObstacleSpec, Role] | None:
        """An obstacle over interior waypoint wp (0-based index into the waypoints): inside
        0.6 of its radius, or (constant velocity) crossing it when the drone gets there."""
        s = float(self.path.cum[wp])
        p, d, _leg = self.path.at(s)
        t = self.path.time_at(s)

        def at(tr: _Traits) -> tuple[F64, F64]:
            if tr.motion == "constant_velocity":
                return self.crossing_at(tr, p, t, d)
            ang, dist = self.u((0.0, 2 * math.pi)), self.u((0.0, 0.6 * tr.radius_m))
            return p + dist * np.array([math.cos(ang), math.sin(ang)]), np.zeros(2)

        got = self.place(at)
        if got is None:
            return None
        o = replace(got[0], id=oid)
        return o, Role(oid, "corner", wp, time_s=t if o.motion == "constant_velocity" else 0.0)

    def pair(self, ids: tuple[str, str]) -> tuple[list[ObstacleSpec], list[Role]] | None:
        """Two obstacles (never constant velocity) across the path with a gap between their edges."""
        a_tr, b_tr = self.traits(allow_cv=False), self.traits(allow_cv=False)
        for i in range(_ATTEMPTS):
            if i and i % 20 == 0:
                a_tr, b_tr = self.traits(motion=a_tr.motion), self.traits(motion=b_tr.motion)
            s = self.u((0.0, float(self.path.cum[-1])))
            p, d, leg = self.path.at(s)
            n = np.array([-d[1], d[0]])
            gap = self.u(self.k.gap_width_m)
            mid = self.u((-gap / 2, gap / 2))
            ca, cb = p + (mid + gap / 2 + a_tr.radius_m) * n, p + (mid - gap / 2 - b_tr.radius_m) * n
            if self.clear(a_tr, ca, np.zeros(2)) and self.clear(b_tr, cb, np.zeros(2)):
                g = round(gap, 3)
                return ([self.spec(ids[0], ca, a_tr, np.zeros(2)), self.spec(ids[1], cb, b_tr, np.zeros(2))],
                        [Role(ids[0], "pair", leg, ids[1], g), Role(ids[1], "pair", leg, ids[0], g)])
        return None

    def goal_crosser(self, oid: str) -> tuple[ObstacleSpec, Role] | None:
        """A constant-velocity obstacle over the goal when the drone gets there (start kept clear)."""
        s = float(self.path.cum[-1])
        p, d, leg = self.path.at(s)
        t = self.path.time_at(s)
        got = self.place(lambda tr: self.crossing_at(tr, p, t, d), goal_too=False, motion="constant_velocity")
        return None if got is None else (replace(got[0], id=oid), Role(oid, "goal-crossing", leg, time_s=t))


class _Retry(Exception):
    """No placement of an obstacle kept the start and goal clear: draw the world again."""


def _mission(rng: np.random.Generator, k: Knobs) -> tuple[F64, float]:
    legs = int(rng.integers(k.legs[0], k.legs[1] + 1))
    h = float(rng.uniform(*k.altitude_m))
    heading = float(rng.uniform(0.0, 2 * math.pi))
    pts = [np.array([0.0, 0.0, h])]
    for i in range(legs):
        if i:
            heading += math.radians(float(rng.uniform(*k.turn_deg))) * (1.0 if rng.random() < 0.5 else -1.0)
        L = float(rng.uniform(*k.leg_length_m))
        pts.append(pts[-1] + L * np.array([math.cos(heading), math.sin(heading), 0.0]))
    return np.asarray(pts), float(rng.uniform(*k.speed_m_s))


def _obstacles(dr: _Draw, count: int, wps: F64) -> tuple[list[ObstacleSpec], list[Role]]:
    k, rng = dr.k, dr.rng
    obs: list[ObstacleSpec] = []
    roles: list[Role] = []

    def add(got: tuple[ObstacleSpec, Role] | None) -> None:
        if got is not None:
            obs.append(got[0])
            roles.append(got[1])

    for wp in range(1, len(wps) - 1):
        if len(obs) < count and rng.random() < k.waypoint_inside_probability:
            add(dr.corner(f"o{len(obs) + 1}", wp))
    if len(obs) < count and rng.random() < k.goal_crossing_probability:
        add(dr.goal_crosser(f"o{len(obs) + 1}"))
    while len(obs) < count:
        if count - len(obs) >= 2 and rng.random() < k.pair_probability:
            got = dr.pair((f"o{len(obs) + 1}", f"o{len(obs) + 2}"))
            if got is not None:
                obs.extend(got[0])
                roles.extend(got[1])
                continue
        add(dr.near(f"o{len(obs) + 1}"))
    return obs, roles


def generate_world(seed: int, knobs: Knobs | None = None) -> World:
    """One world, deterministic for (seed, knobs)."""
    k = knobs or Knobs()
    rng = np.random.default_rng([seed, 27])
    count = int(rng.integers(k.obstacles[0], k.obstacles[1] + 1))
    for attempt in range(100):
        if attempt % 10 == 0:  # a mission gets ten draws of its obstacles: short ones are not drawn out
            wps, speed = _mission(rng, k)
            mission = MissionSpec(kind="waypoints", waypoints_enu_m=tuple((float(p[0]), float(p[1]), float(p[2]))
                                                                          for p in wps), speed_m_s=speed)
            vehicle = VehicleSpec(start_enu_m=(0.0, 0.0, 0.0), start_yaw_enu_rad=math.atan2(wps[1, 1], wps[1, 0]))
            probe = Scenario(ScenarioInfo(name=f"world-{seed}"), vehicle, mission)
            path = _Path(wps, speed, float(wps[0, 2]) / mission.takeoff_speed_m_s)
        dr = _Draw(rng, k, path, time_limit_s(probe), np.zeros(2), wps[-1, :2])
        try:
            obs, roles = _obstacles(dr, count, wps)
        except _Retry:
            continue
        lo = np.min(wps[:, :2], axis=0) - 40.0
        hi = np.max(wps[:, :2], axis=0) + 40.0
        env = EnvironmentSpec(bounds_min_enu_m=(float(lo[0]), float(lo[1]), 0.0),
                              bounds_max_enu_m=(float(hi[0]), float(hi[1]), max(30.0, float(wps[0, 2]) + 15.0)))
        by_id = {o.id: o for o in obs}
        head = (f"tools.worlds seed {seed}: {len(wps) - 1} legs at {speed:.2f} m/s; "
                + ("goal crossed" if any(r.kind == "goal-crossing" for r in roles) else "goal clear") + "; ")
        info = ScenarioInfo(name=f"world-{seed}", description=head + "; ".join(r.text(by_id[r.obstacle_id])
                                                                              for r in roles))
        sc = Scenario(info, vehicle, mission, tuple(obs), DetectorSpec(), environment=env)
        return World(seed, sc, tuple(roles))
    raise RuntimeError(f"tools.worlds: seed {seed}: no world keeps the start and goal clear with these knobs ({k})")


def generate(seed: int, **knobs: Any) -> Scenario:
    """The scenario of one generated world: generate(7, legs=(2, 2), obstacles=(6, 6))."""
    return generate_world(seed, make_knobs(knobs)).scenario


def make_knobs(values: dict[str, Any]) -> Knobs:
    """Knobs from keyword values (lists become tuples); an unknown knob is named."""
    names = {f.name for f in fields(Knobs)}
    bad = sorted(set(values) - names)
    if bad:
        raise ConfigError([(b, f"unknown knob (allowed: {', '.join(sorted(names))})") for b in bad])
    given: dict[str, Any] = {n: tuple(v) if isinstance(v, list) else v for n, v in values.items()}
    return replace(Knobs(), **given)


# --- edits of a given scenario ---------------------------------------------------------------
def crossing_obstacles(sc: Scenario) -> Scenario:
    """The scenario's obstacles replaced by four on constant-velocity paths that cross the
    mission's path where the drone gets there: each starts beside the path at the distance
    it covers at 0.6 or 1 m/s by the drone's arrival, alternately from either side (the
    `crossing` experiment's world)."""
    from smpc_offboard.core.missions import Mission

    mission = Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m, float))
    obs = []
    for i, frac in enumerate((0.25, 0.45, 0.65, 0.85)):
        t_cross = frac * mission.duration_s
        p = mission.sample(np.array([t_cross])).pos_enu_m[0, :2]
        d = mission.direction_xy(t_cross)
        normal = np.array([-d[1], d[0]]) * (1.0 if i % 2 == 0 else -1.0)
        speed = 0.6 + 0.4 * (i % 2)                                   # 0.6 and 1.0 m/s
        c0 = p + normal * speed * (t_cross + 3.0)                     # + the take-off
        obs.append(ObstacleSpec(id=f"x{i + 1}", center_enu_m=(float(c0[0]), float(c0[1])), radius_m=2.0,
                                motion="constant_velocity",
                                velocity_enu_m_s=(float(-normal[0] * speed), float(-normal[1] * speed)),
                                accel_noise_m_s2=0.05, max_speed_m_s=1.0))
    return replace(sc, obstacles=tuple(obs))


EDITS: dict[str, Callable[[Scenario], Scenario]] = {"crossing": crossing_obstacles}


# --- TOML ------------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def _toml_table(name: str, table: dict[str, Any], header: str) -> list[str]:
    lines = [header.format(name)]
    lines += [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return lines


def scenario_toml(sc: Scenario, heading: str, notes: dict[str, str] | None = None) -> str:
    """A scenario as a TOML file (load_scenario reads it back), a comment first, and each
    obstacle with its note, if any."""
    data = to_data(sc)
    out = [f"# {heading}"]
    for name in ("scenario", "vehicle", "mission", "detector", "wind", "environment"):
        out += ["", *_toml_table(name, data[name], "[{}]")]
    for o, od in zip(sc.obstacles, data["obstacles"], strict=True):
        note = (notes or {}).get(o.id)
        out += ["", *([f"# {note}"] if note else []), *_toml_table("obstacles", od, "[[{}]]")]
    return "\n".join(out) + "\n"


def to_toml(world: World) -> str:
    """The scenario as a TOML file, each obstacle with a comment saying what it is."""
    roles = {r.obstacle_id: r for r in world.roles}
    return scenario_toml(world.scenario, f"generated by `python -m tools.worlds --seed {world.seed}`: "
                         f"{world.scenario.scenario.description}",
                         {o.id: roles[o.id].text(o) for o in world.scenario.obstacles})


def write(world: World, folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{world.scenario.name}.toml"
    path.write_text(to_toml(world))
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.worlds", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, required=True, help="the first world's seed")
    ap.add_argument("--count", type=int, default=1, help="worlds SEED .. SEED+COUNT-1")
    ap.add_argument("--out", type=Path, default=Path("runs/worlds"), help="folder of the TOML files")
    ap.add_argument("--set", action="append", default=[], metavar="KNOB=VALUE",
                    help="a knob, e.g. legs=[2,3] or waypoint_inside_probability=1.0")
    return ap


def main(argv: list[str] | None = None, echo: Callable[[str], None] = print) -> int:
    a = build_parser().parse_args(argv)
    try:
        knobs = make_knobs(dict(parse_override(kv) for kv in a.set))
    except (ConfigError, TypeError) as e:
        print(f"tools.worlds: {e}", file=sys.stderr)
        return 2
    for seed in range(a.seed, a.seed + a.count):
        echo(str(write(generate_world(seed, knobs), a.out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
