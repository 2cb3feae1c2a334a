"""Scoring a loopback flight from the two truth logs (both on the wall clock).

Collisions as the paper counts them (design.md): at the MPC step (10 Hz), a step at which
the vehicle's true distance to an obstacle's true centre is below the obstacle radius;
events are entries into collision; plus the minimum clearance.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from smpc_offboard.contracts.scenario import Scenario
    from tools.sim import FlightRecord


@dataclass
class Score:
    goal_reached: bool
    flight_time_s: float | None
    collisions: int
    collision_events: int
    min_clearance_m: float
    max_speed_m_s: float
    samples: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def read_vehicle_truth(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    keys = ["t_unix_s", "x_enu_m", "y_enu_m", "z_enu_m", "vx_enu_m_s", "vy_enu_m_s", "vz_enu_m_s"]
    out = {k: np.array([float(r[k]) for r in rows]) for k in keys}
    out["armed"] = np.array([int(r["armed"]) for r in rows])
    out["mode"] = np.array([r["mode"] for r in rows])
    return out


def read_obstacle_truth(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    per: dict[str, list[tuple[float, float, float, float]]] = {}
    with path.open() as fh:
        for r in csv.DictReader(fh):
            per.setdefault(r["id"], []).append((float(r["t_unix_s"]), float(r["x_enu_m"]), float(r["y_enu_m"]),
                                                float(r["radius_m"])))
    out = {}
    for k, rows in per.items():
        a = np.array(rows)
        out[k] = (a[:, 0], a[:, 1:3], float(a[-1, 3]))
    return out


@dataclass
class Steps:
    """A flight at the scorer's clock: the sample times, the vehicle's positions there and,
    per obstacle, its true centre (zero-order hold) and the vehicle's clearance to its edge
    (negative: inside; inf before the obstacle's first truth)."""

    ts: np.ndarray
    pos_enu_m: np.ndarray
    centre_xy: dict[str, np.ndarray]
    clearance_m: dict[str, np.ndarray]
    radius_m: dict[str, float]
    vel_enu_m_s: np.ndarray | None = None   # the vehicle's velocity there, if the track had it

    def inside(self) -> np.ndarray:
        """The collision steps: a sample inside any obstacle's radius."""
        coll = np.zeros(len(self.ts), dtype=bool)
        for d in self.clearance_m.values():
            coll |= d < 0.0
        return coll


def sample_steps(t: np.ndarray, pos_enu_m: np.ndarray, armed: np.ndarray,
                 obstacles: dict[str, tuple[np.ndarray, np.ndarray, float]], hz: float = 10.0,
                 vel_enu_m_s: np.ndarray | None = None) -> Steps | None:
    """The vehicle sampled at `hz` from its first to its last armed sample (linear
    interpolation, its velocity too if given), each obstacle held at its last true position
    at or before the sample (zero-order hold, as the truth stream updates at each redraw).
    None: never armed."""
    on = np.nonzero(armed)[0]
    if len(on) == 0:
        return None
    t0, t1 = t[on[0]], t[on[-1]]
    ts = np.arange(t0, t1 + 1e-9, 1.0 / hz)
    pos = np.stack([np.interp(ts, t, pos_enu_m[:, k]) for k in range(3)], axis=1)
    centres, clear = {}, {}
    for oid, (ot, op, r) in obstacles.items():
        idx = np.searchsorted(ot, ts, side="right") - 1  # zero-order hold: the last truth at or before
        ok = idx >= 0
        c = np.full((len(ts), 2), np.nan)
        c[ok] = op[idx[ok]]
        d = np.full(len(ts), np.inf)
        d[ok] = np.linalg.norm(pos[ok, :2] - op[idx[ok]], axis=1) - r
        centres[oid], clear[oid] = c, d
    vel = None if vel_enu_m_s is None else np.stack([np.interp(ts, t, vel_enu_m_s[:, k]) for k in range(3)], axis=1)
    return Steps(ts, pos, centres, clear, {oid: float(o[2]) for oid, o in obstacles.items()}, vel)


def score_tracks(t: np.ndarray, pos_enu_m: np.ndarray, armed: np.ndarray,
                 obstacles: dict[str, tuple[np.ndarray, np.ndarray, float]], goal_enu_m: np.ndarray,
                 goal_tol_m: float, speed_m_s: np.ndarray | None = None, hz: float = 10.0) -> Score:
    """The one collision scorer (loopback demo, tests, in-process simulator, experiments).

    t, pos_enu_m (T, 3), armed (T,): the vehicle's true track. obstacles: id -> (stamps,
    true positions (K, 2), radius). Sampled by `sample_steps`. A collision step is a sample
    inside an obstacle's radius (r_obs, not r_obs + r_safe)."""
    st = sample_steps(t, pos_enu_m, armed, obstacles, hz)
    if st is None:
        return Score(False, None, 0, 0, float("inf"), 0.0, 0)
    on = np.nonzero(armed)[0]
    if speed_m_s is None:
        dt = np.diff(t)
        step = np.linalg.norm(np.diff(pos_enu_m, axis=0), axis=1)
        speed_m_s = np.concatenate([[0.0], step / np.where(dt > 0, dt, 1)])
    dist_goal = np.linalg.norm(st.pos_enu_m - goal_enu_m, axis=1)
    reached = np.nonzero(dist_goal <= goal_tol_m)[0]
    coll = st.inside()
    min_clear = min((float(np.min(d)) for d in st.clearance_m.values() if len(d)), default=float("inf"))
    events = int(np.sum(coll[1:] & ~coll[:-1]) + (1 if len(coll) and coll[0] else 0))
    ts = st.ts
    return Score(bool(len(reached)), float(ts[reached[0]] - ts[0]) if len(reached) else None, int(np.sum(coll)),
                 events, min_clear, float(np.max(speed_m_s[on[0]:on[-1] + 1])), len(ts))


def score(vehicle_csv: Path, obstacles_csv: Path | None, goal_enu_m: np.ndarray, goal_tol_m: float,
          hz: float = 10.0) -> Score:
    """score_tracks on the two truth logs of a loopback flight."""
    v = read_vehicle_truth(vehicle_csv)
    pos = np.stack([v["x_enu_m"], v["y_enu_m"], v["z_enu_m"]], axis=1)
    speed = np.linalg.norm(np.stack([v["vx_enu_m_s"], v["vy_enu_m_s"], v["vz_enu_m_s"]], 1), axis=1)
    obs = read_obstacle_truth(obstacles_csv) if obstacles_csv is not None and obstacles_csv.exists() else {}
    return score_tracks(v["t_unix_s"], pos, v["armed"], obs, goal_enu_m, goal_tol_m, speed, hz)


# --- vehicles against each other (a fleet) ------------------------------------------------------
@dataclass
class PairScore:
    """Vehicle-vehicle collisions of a fleet, at the scorer's 10 Hz: a collision step is a
    sample at which two armed vehicles' centres are closer than their two radii (a step per
    pair); events are entries into collision; the least centre distance and the least
    clearance (distance less the two radii) over every pair, both armed."""

    steps: int
    events: int
    min_distance_m: float
    min_clearance_m: float
    pairs: dict[str, int]         # "i-j" -> collision steps, the pairs that had any
    samples: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _latest_at(t_rec: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """The index of the latest record at or before each sample time (the first for earlier ones)."""
    return np.clip(np.searchsorted(t_rec, ts, side="right") - 1, 0, len(t_rec) - 1)


def score_pairs(t: np.ndarray, pos_enu_m: np.ndarray, armed: np.ndarray, radii_m: np.ndarray,
                hz: float = 10.0) -> PairScore:
    """t (T,) the common times, pos_enu_m (V, T, 3) the vehicles' true positions there, armed
    (V, T), radii_m (V,): sampled at hz from the first to the last sample (the latest record
    at or before each sample), 3-D centre distances."""
    if len(t) == 0 or len(radii_m) < 2:
        return PairScore(0, 0, float("inf"), float("inf"), {}, 0)
    ts = np.arange(t[0], t[-1] + 1e-9, 1.0 / hz)
    idx = _latest_at(t, ts)
    return _pair_counts(pos_enu_m[:, idx], armed[:, idx].astype(bool), np.asarray(radii_m, float))


def _pair_counts(p: np.ndarray, on: np.ndarray, radii_m: np.ndarray) -> PairScore:
    """Pairs both armed and closer than their radii summed, on samples already in common: p (V, S, 3), on (V, S)."""
    v = len(radii_m)
    steps = events = 0
    dmin = cmin = float("inf")
    pairs: dict[str, int] = {}
    for i in range(v):
        for j in range(i + 1, v):
            both = on[i] & on[j]
            if not both.any():
                continue
            d = np.linalg.norm(p[i] - p[j], axis=1)
            hit = both & (d < radii_m[i] + radii_m[j])
            dmin = min(dmin, float(d[both].min()))
            cmin = min(cmin, float(d[both].min()) - float(radii_m[i] + radii_m[j]))
            n = int(hit.sum())
            if n:
                pairs[f"{i}-{j}"] = n
                steps += n
                events += int(np.sum(hit[1:] & ~hit[:-1]) + hit[0])
    return PairScore(steps, events, dmin, cmin, pairs, p.shape[1])


def score_truth_pairs(truths: list[dict[str, np.ndarray]], radii_m: np.ndarray, hz: float = 10.0) -> PairScore:
    """score_pairs of vehicles recorded apart (each its mock's truth log, read_vehicle_truth),
    sampled once at hz over the time any of them was recorded: a vehicle counts only within
    its own log (before its first record or after its last it is not there), at its latest
    record at or before each sample."""
    if len(truths) < 2:
        return PairScore(0, 0, float("inf"), float("inf"), {}, 0)
    t0 = min(float(tr["t_unix_s"][0]) for tr in truths)
    t1 = max(float(tr["t_unix_s"][-1]) for tr in truths)
    ts = np.arange(t0, t1 + 1e-9, 1.0 / hz)
    pos = np.zeros((len(truths), len(ts), 3))
    on = np.zeros((len(truths), len(ts)), bool)
    for k, tr in enumerate(truths):
        t_rec = tr["t_unix_s"]
        i = _latest_at(t_rec, ts)
        pos[k] = np.column_stack([tr["x_enu_m"][i], tr["y_enu_m"][i], tr["z_enu_m"][i]])
        on[k] = (tr["armed"][i] > 0) & (ts >= t_rec[0]) & (ts <= t_rec[-1])
    return _pair_counts(pos, on, np.asarray(radii_m, float))


# --- where on the mission, why, and the path's shape -------------------------------------------
TAKEOFF_BELOW_M = 1.0   # the take-off lasts until the vehicle is this close below the path's first height


@dataclass(frozen=True)
class MissionPlaces:
    """The places of a line or waypoint mission: the take-off (until the vehicle first
    reaches the path's height), `goal` (within place_radius_m of the last waypoint),
    `corner i` (within place_radius_m of interior waypoint i, 0-based: between leg i and leg
    i+1), `leg i` (1-based, the nearest leg), `transfer` (from the take-off to the first
    waypoint, if it is elsewhere). Other mission kinds have one leg through their waypoints
    or none: `path`. Horizontal distances (the obstacles are cylinders)."""

    start_enu_m: np.ndarray
    waypoints_enu_m: np.ndarray     # (n, 3)
    place_radius_m: float = 3.0

    @classmethod
    def of(cls, mission: Any, start_enu_m: Any, place_radius_m: float = 3.0) -> MissionPlaces:
        """From a scenario's MissionSpec and the vehicle's start."""
        wps = np.asarray(mission.waypoints_enu_m, float).reshape(-1, 3)
        return cls(np.asarray(start_enu_m, float), wps, place_radius_m)

    def _polyline(self) -> tuple[np.ndarray, list[str]]:
        pts, names = [self.start_enu_m[:2]], []
        if len(self.waypoints_enu_m) and np.linalg.norm(self.waypoints_enu_m[0, :2] - self.start_enu_m[:2]) > 1e-6:
            pts.append(self.waypoints_enu_m[0, :2])
            names.append("transfer")
        for i in range(1, len(self.waypoints_enu_m)):
            pts.append(self.waypoints_enu_m[i, :2])
            names.append(f"leg {i}")
        if len(pts) == 1:  # no path to speak of: the start alone
            pts.append(pts[0] + np.array([1e-6, 0.0]))
            names.append("path")
        return np.asarray(pts), names

    def takeoff_mask(self, pos_enu_m: np.ndarray) -> np.ndarray:
        """True for the samples before the vehicle first reaches the path's height."""
        h = self.waypoints_enu_m[0, 2] if len(self.waypoints_enu_m) else 0.0
        up = np.nonzero(pos_enu_m[:, 2] >= h - TAKEOFF_BELOW_M)[0]
        mask = np.ones(len(pos_enu_m), dtype=bool)
        mask[up[0] if len(up) else len(mask):] = False
        return mask

    def nearest_leg(self, xy: np.ndarray) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
        """Per point (S, 2): the index of the nearest polyline segment, the segments' names,
        their unit left normals (K, 2) and each point's distance to the path (S,)."""
        pts, names = self._polyline()
        a, b = pts[:-1], pts[1:]
        ab = b - a
        L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
        u = np.clip(np.einsum("skd,kd->sk", xy[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
        d = np.linalg.norm(xy[:, None, :] - (a[None] + u[..., None] * ab[None]), axis=2)
        unit = ab / np.sqrt(L2)[:, None]
        return np.argmin(d, axis=1), names, np.stack([-unit[:, 1], unit[:, 0]], axis=1), np.min(d, axis=1)

    def zones(self, xy: np.ndarray) -> np.ndarray:
        """Per point: -1 away from any waypoint zone, n - 1 within the goal's, i within interior waypoint i's."""
        out = np.full(len(xy), -1)
        n = len(self.waypoints_enu_m)
        for i in range(1, n):  # the goal last: it wins where zones overlap
            near = np.linalg.norm(xy - self.waypoints_enu_m[i, :2], axis=1) <= self.place_radius_m
            out[near] = i
        return out

    def places(self, pos_enu_m: np.ndarray) -> list[str]:
        """The place of each sample (S, 3) of a track that starts at the take-off."""
        xy = pos_enu_m[:, :2]
        leg, names, _, _ = self.nearest_leg(xy)
        zone = self.zones(xy)
        takeoff = self.takeoff_mask(pos_enu_m)
        goal = len(self.waypoints_enu_m) - 1
        return ["take-off" if takeoff[s] else "goal" if zone[s] == goal and goal > 0 else
                f"corner {zone[s]}" if zone[s] > 0 else names[leg[s]] for s in range(len(xy))]


@dataclass(frozen=True)
class Cause:
    """Collision steps with one obstacle at one place of the mission."""

    obstacle_id: str
    motion: str
    radius_m: float
    place: str
    steps: int
    max_depth_m: float      # the deepest inside its radius, m

    def as_dict(self) -> dict[str, Any]:
        return {"obstacle": self.obstacle_id, "motion": self.motion, "radius_m": round(self.radius_m, 3),
                "place": self.place, "steps": self.steps, "max_depth_m": round(self.max_depth_m, 3)}


def collision_causes(steps: Steps, places: MissionPlaces, kinds: dict[str, tuple[str, float]]) -> list[Cause]:
    """Every collision step by obstacle and place (kinds: id -> (motion, radius)). A step
    inside two obstacles is one of the flight's collision steps but counts for each."""
    where = places.places(steps.pos_enu_m)
    out = []
    for oid, d in steps.clearance_m.items():
        inside = np.nonzero(d < 0.0)[0]
        by_place: dict[str, list[float]] = {}
        for s in inside:
            by_place.setdefault(where[s], []).append(float(-d[s]))
        motion, radius = kinds.get(oid, ("unknown", float("nan")))
        out += [Cause(oid, motion, radius, p, len(v), max(v)) for p, v in by_place.items()]
    return sorted(out, key=lambda c: (-c.steps, c.obstacle_id, c.place))


@dataclass(frozen=True)
class Cusps:
    """The cross-track direction's reversals over a flight, against the obstacles passed."""

    reversals: int
    passed: int

    @property
    def excess(self) -> int:
        """Reversals beyond one per obstacle passed: > 0 is a cusp (a V between obstacles)."""
        return self.reversals - self.passed

    def as_dict(self) -> dict[str, int]:
        return {"reversals": self.reversals, "passed": self.passed, "excess": self.excess}


def cross_track_cusps(steps: Steps, places: MissionPlaces, goal_tol_m: float, deadband_m_s: float = 0.5,
                      pass_margin_m: float = 3.0) -> Cusps:
    """Reversals of the cross-track direction and the obstacles passed, from the take-off's
    end to the first arrival at the goal, outside the waypoints' zones.

    The cross-track velocity is the vehicle's horizontal velocity along the left normal of
    the nearest leg. Its sign is read with a deadband (a Schmitt trigger): it becomes +1
    above +deadband_m_s and -1 below -deadband_m_s and otherwise keeps its last value, so a
    wobble smaller than the deadband (noise, the redraws' jitter) never counts; a reversal is
    a change from +1 to -1 or back. The sign starts unknown (0) on each leg and again after
    a waypoint's zone, where the path itself turns. 0.5 m/s is a heading 10 degrees off the
    path at 3 m/s. An obstacle is passed when, in that part of the flight, the vehicle came
    within pass_margin_m of its edge while its edge was within pass_margin_m of the mission's
    path (an obstacle beside a detour, away from the path, is not one the path had to pass).
    Going around one obstacle reverses once (out, back); a V between two obstacles on the
    same side adds two."""
    if steps.vel_enu_m_s is None:
        raise ValueError("cross_track_cusps: the steps carry no velocity")
    pos = steps.pos_enu_m
    goal = places.waypoints_enu_m[-1]
    at_goal = np.nonzero(np.linalg.norm(pos - goal, axis=1) <= goal_tol_m)[0]
    end = int(at_goal[0]) if len(at_goal) else len(pos)
    counted = ~places.takeoff_mask(pos)
    counted[end:] = False
    counted &= places.zones(pos[:, :2]) < 0
    leg, _names, normals, _ = places.nearest_leg(pos[:, :2])
    v_lat = np.einsum("sd,sd->s", steps.vel_enu_m_s[:, :2], normals[leg])
    reversals, state, last_leg = 0, 0, -1
    for s in range(len(pos)):
        if not counted[s] or leg[s] != last_leg:
            state = 0
        last_leg = leg[s] if counted[s] else -1
        if not counted[s]:
            continue
        new = 1 if v_lat[s] > deadband_m_s else -1 if v_lat[s] < -deadband_m_s else state
        reversals += int(state != 0 and new != state)
        state = new
    passed = 0
    for oid, d in steps.clearance_m.items():
        near = counted & (d <= pass_margin_m)
        if near.any():
            edge_to_path = places.nearest_leg(steps.centre_xy[oid][near])[3] - steps.radius_m[oid]
            passed += bool(np.any(edge_to_path <= pass_margin_m))
    return Cusps(reversals, passed)


def goal_clear(steps: Steps, goal_xy: np.ndarray, margin_m: float = 0.5) -> bool:
    """At the track's last sample, no obstacle's radius plus margin_m (r_safe) covers the goal."""
    for oid, c in steps.centre_xy.items():
        if len(c) and np.all(np.isfinite(c[-1])) and np.linalg.norm(c[-1] - goal_xy) < steps.radius_m[oid] + margin_m:
            return False
    return True


def flight_figures(fl: FlightRecord, sc: Scenario, r_safe_m: float, summary: dict[str, Any]) -> dict[str, Any]:
    """What a result row records of a simulated flight beyond its summary: its collision steps
    by cause, the path's cusps, how it ended and whether the goal was clear then (a waypoint
    or line mission; {} for another)."""
    if sc.mission.kind not in ("line", "waypoints"):
        return {}
    st = sample_steps(fl.t, fl.pos_enu_m, fl.armed, fl.obstacles, vel_enu_m_s=fl.vel_enu_m_s)
    if st is None:
        return {}
    places = MissionPlaces.of(sc.mission, sc.vehicle.start_enu_m)
    kinds: dict[str, tuple[str, float]] = {o.id: (o.motion, o.radius_m) for o in sc.obstacles}
    causes = collision_causes(st, places, kinds)
    goal = places.waypoints_enu_m[-1]
    reason = summary.get("exit_reason") or ("goal" if summary["goal_reached"] else "time limit")
    return {"causes": [c.as_dict() for c in causes],
            "depth_max_m": round(max((c.max_depth_m for c in causes), default=0.0), 3),
            "cusps": cross_track_cusps(st, places, sc.mission.goal_tolerance_m).as_dict(),
            "end": {"reason": reason, "exit_code": summary.get("exit_code"),
                    "goal_distance_m": round(float(((st.pos_enu_m[-1] - goal) ** 2).sum() ** 0.5), 3),
                    "place": places.places(st.pos_enu_m)[-1]},
            "goal_clear_at_end": goal_clear(st, goal[:2], r_safe_m)}
