"""A guide path through what the vehicle knows: the mission's route around the predicted obstacles.

The MPC sees 3 s ahead and linearizes its rows at the last plan: a waypoint inside an obstacle
pulls it in, a corner beside one turns it late, and two obstacles close together push it from
one side to the other (a cusp in the path). The guide looks further: a few times a second,
outside the control tick, it plans the shortest route from the vehicle through the mission's
own waypoints (the next ones, up to `lookahead_m` along the mission) around every obstacle,
each inflated to the distance the chance constraints will keep (r_obs + r_safe +
Phi^-1(1 - delta) sigma + a clearance, and for a moving one the way it goes in
`motion_lookahead_s`), one that clearly moves swept along its way until the vehicle could
reach it (so that the route crosses behind it). Each leg is a shortest path in the visibility
graph of the inflated disks (their circumscribed polygons' vertices; scipy's Dijkstra). A corner inside an
obstacle is moved to the nearest free point on the route's side (the mission's waypoints
still say where the vehicle goes), or passed by where the route would have to turn back
from it (not where the mission itself turns back: a loop's legs are flown); a route with no
way through is `blocked`; a goal inside an obstacle is `covered` and waited for at the
nearest free point. The reference then follows the guide at the
mission's speed (reference.py); the MPC keeps its rows and its risk budget as before. Pure:
what it plans from is passed in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from smpc_offboard.contracts.tomlconf import spec
from smpc_offboard.contracts.types import ObstaclePrediction
from smpc_offboard.core import chance
from smpc_offboard.core.missions import Mission, TimedPath

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class GuideConfig:
    enabled: bool = spec(True, doc="false: the reference is the mission's own path (the MPC alone goes round)")
    period_s: float = spec(0.5, gt=0.0, le=10.0, doc="replan this often (outside the control tick)")
    delta: float = spec(0.002, gt=0.0, le=0.5, doc="each obstacle inflated by Phi^-1(1 - delta) sigma beyond "
                                                    "r_obs + r_safe: what the chance constraints keep")
    clearance_m: float = spec(0.5, ge=0.0, doc="and by this, so that the reference lies outside the rows")
    motion_lookahead_s: float = spec(1.5, ge=0.0, doc="a moving obstacle also by its speed times this")
    lookahead_m: float = spec(60.0, gt=5.0, doc="plan this far along the mission")
    polygon_sides: int = spec(12, ge=6, le=32, doc="sides of the polygon that stands for an inflated obstacle")


@dataclass(frozen=True)
class GuideObstacle:
    obstacle_id: str
    center_xy: F64
    radius_m: float   # inflated


@dataclass(frozen=True)
class GuideRequest:
    """What the planner plans from: a snapshot at time t."""

    t: float
    pos_enu_m: F64
    progress_s: float
    obstacles: tuple[GuideObstacle, ...]


@dataclass(frozen=True)
class GuidePath:
    t: float                  # the request's time
    path: TimedPath           # world ENU, from the request's position, at the mission's speed
    end_progress_s: float     # the mission's progress at the guide's end
    detour: bool              # it leaves the mission's own path
    blocked: str = ""         # why there is no way through ("" when there is)
    covered: str = ""         # the obstacle over the goal ("" when the goal is clear)
    moved: tuple[str, ...] = ()   # the waypoints moved out of an obstacle, or passed by
    marks_t_s: F64 | None = None          # times along the guide at which ...
    marks_progress_s: F64 | None = None   # ... the mission's progress is this (its waypoints reached or passed by)

    def marks_around(self, guide_progress_s: float, default_s: float) -> tuple[float, float]:
        """The mission's progress at the marks either side of a time along the guide (the
        waypoints it had reached and the next; default_s and the guide's end without marks)."""
        if self.marks_t_s is None or self.marks_progress_s is None:
            return default_s, self.end_progress_s
        i = int(np.searchsorted(self.marks_t_s, guide_progress_s, side="right"))
        last = len(self.marks_t_s) - 1
        return float(self.marks_progress_s[min(max(i - 1, 0), last)]), float(self.marks_progress_s[min(i, last)])

    def mission_progress(self, guide_progress_s: float) -> float | None:
        """The mission's progress at a time along the guide (None without marks)."""
        if self.marks_t_s is None or self.marks_progress_s is None:
            return None
        return float(np.interp(guide_progress_s, self.marks_t_s, self.marks_progress_s))


def inflated_obstacles(cfg: GuideConfig, predictions: Sequence[ObstaclePrediction], r_safe_m: float,
                       stage_dt_s: float, gap_width_m: float = 0.0, gap_delta: float = 0.0,
                       from_xy: F64 | None = None, speed_m_s: float = 0.0) -> tuple[GuideObstacle, ...]:
    """Each predicted obstacle as a disk: its mean now, grown beyond r_obs by r_safe + z sigma_max
    + the clearance + (moving) its speed times motion_lookahead_s. Where two obstacles leave a
    gap that a strip of gap_width_m fits with each side backed off by r_safe + Phi^-1(1 - gap_delta)
    sigma, each grows by at most half of what leaves that strip: the risk allocation's gap floor
    (risk.py, capped at gap_delta as well), so that the guide does not close a gap the MPC may
    take. A narrower gap stays closed: too narrow for the budget. Given the vehicle's position
    and the mission's speed, an obstacle that clearly moves is also swept along its way (swept)."""
    if not predictions:
        return ()
    z = float(chance.back_off_factor(cfg.delta))
    means = np.array([p.means_enu_m[0] for p in predictions], dtype=float)
    radii = np.array([p.radius_m for p in predictions], dtype=float)
    grow, sigma, speeds = np.empty(len(predictions)), np.empty(len(predictions)), np.zeros(len(predictions))
    velocity = np.zeros((len(predictions), 2))
    for i, p in enumerate(predictions):
        sigma[i] = math.sqrt(max(float(np.linalg.eigvalsh(p.covs_enu_m2[0])[-1]), 0.0))
        k = min(len(p.means_enu_m) - 1, 10)   # about a second of the prediction: its velocity
        if k:
            velocity[i] = (p.means_enu_m[k] - means[i]) / max(k * stage_dt_s, 1e-9)
            speeds[i] = float(np.hypot(*velocity[i]))
        grow[i] = r_safe_m + z * sigma[i] + cfg.clearance_m + speeds[i] * cfg.motion_lookahead_s
    if gap_width_m > 0.0 and gap_delta > 0.0 and len(predictions) > 1:
        d = np.hypot(*(means[:, None, :] - means[None, :, :]).transpose(2, 0, 1))
        gaps = d - radii[:, None] - radii[None, :]
        np.fill_diagonal(gaps, np.inf)
        j = gaps.argmin(axis=1)
        gap = gaps[np.arange(len(j)), j]
        # the least each side may back off in a gap: r_safe and the gap floor's largest delta
        least = r_safe_m + float(chance.back_off_factor(gap_delta)) * sigma
        wide = gap >= gap_width_m + least + least[j]
        grow = np.where(wide, np.maximum(np.minimum(grow, 0.5 * (gap - gap_width_m)), least), grow)
    disks = [GuideObstacle(p.obstacle_id, means[i], float(radii[i] + grow[i])) for i, p in enumerate(predictions)]
    if from_xy is not None and speed_m_s > 0.0:
        disks += [d for i, o in enumerate(disks) if speeds[i] >= SWEEP_MIN_SPEED_M_S
                  for d in swept(o, velocity[i], np.asarray(from_xy, dtype=float)[:2], speed_m_s)]
    return tuple(disks)


# A crossing obstacle is swept along its way only when it clearly moves: a gaussian redraw's or a
# jittering track's few cm/s are the tracker's noise, and its isotropic growth covers them.
SWEEP_MIN_SPEED_M_S = 0.3
SWEEP_MAX_S = 4.0   # no further than this: the constant-velocity prediction's spread has grown past use
SWEEP_MAX_DISKS = 16   # the chain's links: the visibility graph grows with the square of its vertices


def swept(disk: GuideObstacle, velocity_xy: F64, from_xy: F64, speed_m_s: float) -> list[GuideObstacle]:
    """The disks that sweep a moving obstacle's inflated disk along its velocity until the
    vehicle, at the mission's speed, could reach it (at most SWEEP_MAX_S): where it will be when
    the vehicle gets there. The shortest route then crosses its way behind it, not ahead where
    the gap closes as the vehicle goes for it. Spaced at most half a radius apart, so that the
    chain's waist is at least sqrt(1 - 1/16) = 96.8 % of the disk's radius. The gap floor
    (above) does not trim the chain: a gap that a moving obstacle will close is no gap to take.
    The time to reach assumes the mission's speed; slowed near obstacles the vehicle arrives
    later, and the chain is the shorter side of the truth."""
    v = float(np.hypot(*velocity_xy))
    rel = disk.center_xy - from_xy
    d = float(np.hypot(*rel))
    closing = max(-float(velocity_xy @ rel) / max(d, 1e-9), 0.0)   # the obstacle's speed toward the vehicle
    t_s = min(max(d - disk.radius_m, 0.0) / (speed_m_s + closing), SWEEP_MAX_S)
    length = v * t_s
    n = min(int(math.ceil(length / (0.5 * disk.radius_m))), SWEEP_MAX_DISKS) if length > 1e-6 else 0
    u = velocity_xy / max(v, 1e-9)
    return [GuideObstacle(disk.obstacle_id, disk.center_xy + u * (length * k / n), disk.radius_m)
            for k in range(1, n + 1)]


def _blocked(p: F64, q: F64, centers: F64, radii: F64) -> NDArray[np.bool_]:
    """Per segment p_i -> q_i (E, 2), whether it passes within a disk (E, K)."""
    d = q - p
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    rel = centers[None, :, :] - p[:, None, :]
    t = np.clip(np.einsum("ekj,ej->ek", rel, d) / dd[:, None], 0.0, 1.0)
    off = rel - t[..., None] * d[:, None, :]
    return np.einsum("ekj,ekj->ek", off, off) < (radii * (1.0 - 1e-9))[None, :] ** 2


def _inside(p: F64, centers: F64, radii: F64) -> NDArray[np.bool_]:
    return np.asarray(np.hypot(*(centers - p).T) < radii)


def free_point(p: F64, obstacles: Sequence[GuideObstacle], toward: Sequence[F64] = ()) -> tuple[F64, str]:
    """p, or the nearest point outside every disk (and the id of the disk it was in); of points
    nearly as near, the one that leaves the least way to the `toward` points (the route's
    neighbours: a waypoint at a disk's centre goes out on the route's side)."""
    if not obstacles:
        return p, ""
    centers = np.array([o.center_xy for o in obstacles])
    radii = np.array([o.radius_m for o in obstacles])
    inside = _inside(p, centers, radii)
    if not inside.any():
        return p, ""
    first = obstacles[int(np.flatnonzero(inside)[0])].obstacle_id
    # candidates: out of each disk radially, and round each disk's rim; the nearest free one
    ang = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
    rims = (centers[:, None, :] + (radii[:, None, None] * 1.001) * np.stack([np.cos(ang), np.sin(ang)], -1)[None])
    cand = np.vstack([rims.reshape(-1, 2), centers + (radii * 1.001)[:, None] * _unit(p - centers)])
    cand = cand[~np.array([_inside(c, centers, radii).any() for c in cand])]
    if not len(cand):
        return p, first
    cost = 10.0 * np.hypot(*(cand - p).T)
    for q in toward:
        cost += np.hypot(*(cand - np.asarray(q)[:2]).T)
    return cand[int(np.argmin(cost))], first


def _unit(v: F64) -> F64:
    n = np.hypot(v[:, 0], v[:, 1])
    out = np.tile([1.0, 0.0], (len(v), 1))
    ok = n > 1e-9
    out[ok] = v[ok] / n[ok, None]
    return out


def _leaving(a: F64, centers: F64, radii: F64) -> F64:
    """The disks' radii for a way out of a: a disk that holds a (the vehicle nearer than the
    inflation) shrunk to a's distance from its centre, so that the way may leave it but not go
    deeper."""
    d = np.hypot(*(centers - a).T)
    return np.where(d < radii, np.maximum(d - 1e-6, 0.0), radii)


def shortest_leg(a: F64, b: F64, obstacles: Sequence[GuideObstacle], sides: int) -> F64 | None:
    """The shortest path a -> b (2-D) around the disks, as its corners (M, 2) from a to b;
    None when there is none. From a inside a disk, the edges leaving a may leave it, not go
    deeper (_leaving)."""
    near = [o for o in obstacles if _segment_distance(o.center_xy, a, b) < o.radius_m + 0.5 * float(np.hypot(*(b - a)))]
    if not near:
        return np.vstack([a, b])
    centers = np.array([o.center_xy for o in near])
    radii = np.array([o.radius_m for o in near])
    out_of_a = _leaving(a, centers, radii)
    if not _blocked(a[None], b[None], centers, out_of_a)[0].any():
        return np.vstack([a, b])
    ang = (np.arange(sides) + 0.5) * (2.0 * np.pi / sides)
    ring = np.stack([np.cos(ang), np.sin(ang)], -1) / math.cos(math.pi / sides) * 1.001  # circumscribed, a hair out
    verts = (centers[:, None, :] + radii[:, None, None] * ring[None]).reshape(-1, 2)
    verts = verts[~np.array([_inside(v, centers, radii).any() for v in verts], dtype=bool)] if len(verts) else verts
    nodes = np.vstack([a, b, verts])
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    hit = _blocked(nodes[i], nodes[j], centers, radii)
    from_a = i == 0
    hit[from_a] = _blocked(nodes[i[from_a]], nodes[j[from_a]], centers, out_of_a)
    ok = ~hit.any(axis=1)
    w = np.hypot(*(nodes[j[ok]] - nodes[i[ok]]).T) + 1e-12
    graph = csr_matrix((np.concatenate([w, w]), (np.concatenate([i[ok], j[ok]]), np.concatenate([j[ok], i[ok]]))),
                       shape=(n, n))
    dist, pred = dijkstra(graph, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        return None
    out, k = [1], 1
    while k != 0:
        k = int(pred[k])
        out.append(k)
    return nodes[out[::-1]]


def _segment_distance(c: F64, a: F64, b: F64) -> float:
    d = b - a
    t = float(np.clip((c - a) @ d / max(float(d @ d), 1e-18), 0.0, 1.0))
    return float(np.hypot(*(c - (a + t * d))))


def _route(mission: Mission, after_s: float, end_s: float) -> tuple[F64, F64, F64]:
    """The mission's waypoints (3-D) after after_s and before end_s, then its point at end_s;
    their times on the mission; and the mission's own point before the first of them (its
    waypoint before, or where it starts)."""
    times = mission.waypoint_times_s
    later = (times > after_s + 1e-6) & (times < end_s - 1e-6)
    end = mission.sample(np.array([end_s])).pos_enu_m[0]
    earlier = times <= after_s + 1e-6
    before = mission.waypoints_enu_m[earlier][-1] if earlier.any() else mission.sample(np.zeros(1)).pos_enu_m[0]
    return (np.vstack([mission.waypoints_enu_m[later].reshape(-1, 3), end]), np.concatenate([times[later], [end_s]]),
            before)


@dataclass(frozen=True)
class _Route:
    points: F64                 # (M, 3) from the start through the waypoints
    blocked: str = ""
    covered: str = ""
    moved: tuple[str, ...] = ()
    detour: bool = False
    marks: tuple[tuple[float, float], ...] = ()   # (length along the route, the mission's progress there)

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.points[:, :2], axis=0).T)))


def _route_from(cfg: GuideConfig, start: F64, route: F64, times: F64, before: F64,
                obstacles: Sequence[GuideObstacle], ends_at_goal: bool, start_s: float) -> _Route:
    """The shortest way from start through each waypoint of the route; one inside an obstacle
    is moved to the nearest free point, or passed by where the route would turn back there and
    the mission (from `before`, its point before the route's first) would not; the last, if
    inside, moved (a covered goal is waited for there). Marked with the mission's
    progress at each waypoint reached or passed by (where the route comes nearest it)."""
    corners, z_at, moved = [start[:2]], [float(start[2])], []
    marks, passing = [(0.0, start_s)], []
    covered, detour, a, along = "", False, start[:2], 0.0
    for k, wp in enumerate(route):
        last = k == len(route) - 1
        b, hit = free_point(wp[:2], obstacles, (a, route[min(k + 1, len(route) - 1)]))
        if hit:
            detour = True
            prev = (before if k == 0 else route[k - 1])[:2]
            if not last and not _turns_back(wp[:2] - prev, route[k + 1][:2] - wp[:2]) \
                    and _doubles_back(a, b, free_point(route[k + 1][:2], obstacles)[0], obstacles, cfg):
                # a corner inside an obstacle whose nearest free point the route would have to come
                # back from: passed by, on the way round that obstacle to the next; the mission's own
                # sharp corner is not (it would skip the legs of a loop back toward the start)
                moved.append(f"waypoint {k + 1} inside {hit}: passed by")
                passing.append((wp[:2], float(times[k])))
                continue
            if last and ends_at_goal:
                covered = hit
            elif not last:
                moved.append(f"waypoint {k + 1} out of {hit}")
        leg = shortest_leg(a, b, obstacles, cfg.polygon_sides)
        if leg is None:
            return _Route(np.vstack([start, start]), blocked=f"no way through to waypoint {k + 1}", covered=covered,
                          moved=tuple(moved), detour=True)
        detour = detour or len(leg) > 2
        lengths = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(leg, axis=0).T))])
        marks += [(along + _nearest_along(leg, lengths, p), t) for p, t in passing]
        passing = []
        along += float(lengths[-1])
        marks.append((along, float(times[k])))
        frac = lengths / max(lengths[-1], 1e-9)
        z_at += list(z_at[-1] + frac[1:] * (float(wp[2]) - z_at[-1]))
        corners += list(leg[1:])
        a = b
    return _Route(np.column_stack([np.array(corners), np.array(z_at)]), covered=covered, moved=tuple(moved),
                  detour=detour, marks=tuple(marks))


def _nearest_along(leg: F64, lengths: F64, p: F64) -> float:
    """How far along the polyline leg (its cumulative lengths) it comes nearest p."""
    d = np.diff(leg, axis=0)
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    t = np.clip(np.einsum("ij,ij->i", p - leg[:-1], d) / dd, 0.0, 1.0)
    dist = np.hypot(*(leg[:-1] + t[:, None] * d - p).T)
    i = int(np.argmin(dist))
    return float(lengths[i] + t[i] * (lengths[i + 1] - lengths[i]))


def _turns_back(u: F64, v: F64) -> bool:
    """Whether a way in direction u, then v, turns back (by more than 100 degrees)."""
    nu, nv = float(np.hypot(*u)), float(np.hypot(*v))
    return nu > 1e-9 and nv > 1e-9 and float(u @ v) / (nu * nv) < math.cos(math.radians(100.0))


def _doubles_back(a: F64, b: F64, c: F64, obstacles: Sequence[GuideObstacle], cfg: GuideConfig) -> bool:
    """Whether the way a -> b -> c turns back at b (by more than 100 degrees): b then is a dead
    end the reference could not follow (a path that retraces itself projects ambiguously)."""
    into, out = shortest_leg(a, b, obstacles, cfg.polygon_sides), shortest_leg(b, c, obstacles, cfg.polygon_sides)
    if into is None or out is None:
        return False
    return _turns_back(into[-1] - into[-2], out[1] - out[0])


def _still_free(path: TimedPath, pos_xy: F64, keep_m: float, obstacles: Sequence[GuideObstacle],
                slack_m: float) -> tuple[F64, float] | None:
    """Up to keep_m of a previous guide from its point nearest the vehicle, and the guide's
    time at its end, if no (new) disk, less slack_m, crosses it; else None. (Its far end was
    the lookahead's cut, not a corner to keep.)"""
    pts = path.points[:, :2]
    i = int(np.argmin(np.hypot(*(pts - pos_xy).T)))
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts[i:], axis=0).T))])
    rest = path.points[i:i + int(np.searchsorted(along, keep_m, side="right"))]
    if len(rest) < 2:
        return None
    if obstacles:
        centers = np.array([o.center_xy for o in obstacles])
        radii = np.array([o.radius_m for o in obstacles]) - slack_m
        hit = _blocked(rest[:-1, :2], rest[1:, :2], centers, radii)
        hit[0] = _blocked(rest[:1, :2], rest[1:2, :2], centers, _leaving(pos_xy, centers, radii))[0]
        if hit.any():
            return None
    return rest, float(path.times[i + len(rest) - 1])


def plan(cfg: GuideConfig, mission: Mission, req: GuideRequest, previous: GuidePath | None = None,
         keep_ratio: float = 1.1) -> GuidePath:
    """The guide from the request's position through the mission's next waypoints, up to
    lookahead_m along the mission. A previous guide whose rest is still free is kept (extended
    to the new end) unless the new shortest way is more than keep_ratio shorter: a jittering
    estimate must not flip the route from one side of an obstacle to the other."""
    speed = mission.spec.speed_m_s
    start = np.asarray(req.pos_enu_m, dtype=float)
    # the lookahead's cut is no waypoint: where it falls in a pocket the obstacles close, a nearer cut
    for frac in (1.0, 0.75, 0.5, 0.25):
        end_s = min(req.progress_s + frac * cfg.lookahead_m / speed, mission.duration_s)
        at_goal = end_s >= mission.duration_s - 1e-6
        new = _route_from(cfg, start, *_route(mission, req.progress_s, end_s), req.obstacles, at_goal,
                          req.progress_s)
        if not new.blocked or at_goal:
            break
    if previous is not None and not previous.blocked and not new.blocked:
        # the clearance is a buffer: an old route that a jitter brings within it is still good
        kept_rest = _still_free(previous.path, start[:2], 0.5 * cfg.lookahead_m, req.obstacles, cfg.clearance_m)
        if kept_rest is not None:
            rest, rest_end_s = kept_rest
            # the mission's progress where the kept part ends: projected onto the mission between the
            # old guide's marks either side of it (unbounded, a loop's last leg that passes near
            # would take it, skipping the legs between)
            lo_s, hi_s = previous.marks_around(rest_end_s, req.progress_s)
            cut_s = max(mission.project(rest[-1], lo_s, (-1.0, hi_s - lo_s)), req.progress_s)
            tail = _route_from(cfg, rest[-1], *_route(mission, cut_s, end_s), req.obstacles, at_goal, cut_s)
            kept = np.vstack([start, rest[1:], tail.points[1:]])
            kept_len = float(np.sum(np.hypot(*np.diff(kept[:, :2], axis=0).T)))
            if not tail.blocked and kept_len <= keep_ratio * new.length_m:
                head = float(np.sum(np.hypot(*np.diff(np.vstack([start, rest[1:]])[:, :2], axis=0).T)))
                new = _Route(kept, covered=tail.covered, moved=tail.moved, detour=True,
                             marks=((0.0, req.progress_s), *((head + a, t) for a, t in tail.marks)))
    if new.blocked:
        hold = TimedPath.at_speed(np.vstack([start, start + [1e-3, 0.0, 0.0]]), speed)
        return GuidePath(req.t, hold, req.progress_s, True, blocked=new.blocked, covered=new.covered, moved=new.moved)
    marks = np.array(new.marks) if new.marks else np.array([[0.0, req.progress_s]])
    return GuidePath(req.t, TimedPath.at_speed(new.points, speed), end_s, new.detour, covered=new.covered,
                     moved=new.moved, marks_t_s=marks[:, 0] / speed,
                     marks_progress_s=np.maximum.accumulate(marks[:, 1]))
