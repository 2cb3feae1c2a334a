"""Scoring a loopback flight from the two truth logs (both on the wall clock).

Collisions as the paper counts them (design.md): at the MPC step (10 Hz), a step at which
the vehicle's true distance to an obstacle's true centre is below the obstacle radius;
events are entries into collision; plus the minimum clearance.
"""

from __future__ import annotations

import csv
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np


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


def score_tracks(t: np.ndarray, pos_enu_m: np.ndarray, armed: np.ndarray,
                 obstacles: dict[str, tuple[np.ndarray, np.ndarray, float]], goal_enu_m: np.ndarray,
                 goal_tol_m: float, speed_m_s: np.ndarray | None = None, hz: float = 10.0) -> Score:
    """The one collision scorer (loopback demo, tests, in-process simulator, experiments).

    t, pos_enu_m (T, 3), armed (T,): the vehicle's true track. obstacles: id -> (stamps,
    true positions (K, 2), radius). The vehicle is sampled at `hz` from its first to its
    last armed sample (linear interpolation); each obstacle is held at its last true position
    at or before the sample (zero-order hold, as the truth stream updates at each redraw).
    A collision step is a sample inside an obstacle's radius (r_obs, not r_obs + r_safe)."""
    on = np.nonzero(armed)[0]
    if len(on) == 0:
        return Score(False, None, 0, 0, float("inf"), 0.0, 0)
    t0, t1 = t[on[0]], t[on[-1]]
    ts = np.arange(t0, t1 + 1e-9, 1.0 / hz)
    pos = np.stack([np.interp(ts, t, pos_enu_m[:, k]) for k in range(3)], axis=1)
    if speed_m_s is None:
        dt = np.diff(t)
        step = np.linalg.norm(np.diff(pos_enu_m, axis=0), axis=1)
        speed_m_s = np.concatenate([[0.0], step / np.where(dt > 0, dt, 1)])
    dist_goal = np.linalg.norm(pos - goal_enu_m, axis=1)
    reached = np.nonzero(dist_goal <= goal_tol_m)[0]
    coll = np.zeros(len(ts), dtype=bool)
    min_clear = float("inf")
    for _oid, (ot, op, r) in obstacles.items():
        idx = np.searchsorted(ot, ts, side="right") - 1  # zero-order hold: the last truth at or before
        ok = idx >= 0
        d = np.full(len(ts), np.inf)
        d[ok] = np.linalg.norm(pos[ok, :2] - op[idx[ok]], axis=1) - r
        coll |= d < 0.0
        if len(d):
            min_clear = min(min_clear, float(np.min(d)))
    events = int(np.sum(coll[1:] & ~coll[:-1]) + (1 if len(coll) and coll[0] else 0))
    return Score(bool(len(reached)), float(ts[reached[0]] - t0) if len(reached) else None, int(np.sum(coll)),
                 events, min_clear, float(np.max(speed_m_s[on[0]:on[-1] + 1])), len(ts))


def score(vehicle_csv: Path, obstacles_csv: Path | None, goal_enu_m: np.ndarray, goal_tol_m: float,
          hz: float = 10.0) -> Score:
    """score_tracks on the two truth logs of a loopback flight."""
    v = read_vehicle_truth(vehicle_csv)
    pos = np.stack([v["x_enu_m"], v["y_enu_m"], v["z_enu_m"]], axis=1)
    speed = np.linalg.norm(np.stack([v["vx_enu_m_s"], v["vy_enu_m_s"], v["vz_enu_m_s"]], 1), axis=1)
    obs = read_obstacle_truth(obstacles_csv) if obstacles_csv is not None and obstacles_csv.exists() else {}
    return score_tracks(v["t_unix_s"], pos, v["armed"], obs, goal_enu_m, goal_tol_m, speed, hz)
