"""The in-process closed-loop simulator: the daemon's parts against the mock's, no sockets.

`python -m tools.sim [SCENARIO] [--seed N] [--seconds S] [--set KEY=VALUE ...] [--json]`

The mock vehicle's plant and autopilot (the full nonlinear rigid-body dynamics, rotor lag,
PX4's modes and proof of life) step at their own rate; `mock_vehicle.world`'s obstacles and
detector feed the real `ObstacleTracker`; the real `SmpcController` runs at the daemon's
control rate and its setpoint goes to the autopilot through `smpc_offboard.core.frames`, as the
daemon sends it. The flight procedure is the daemon's: an idle stream, OFFBOARD, arm, a
thrust ramp, the mission, a hold at the goal. Time is simulated (deterministic for a seed).
Collisions are counted by `tools.scoring.score_tracks`, the scorer of the loopback demo.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.autopilot import Autopilot
from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.app.config import controller_for_scenario
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.scenario import Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError, load_section
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, Setpoint, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.frames import euler_zxy_from_quat
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from tools.scoring import Score, score_tracks

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SimOptions:
    seed: int = 0
    seconds: float = 90.0               # simulated time limit
    control_hz: float = 50.0            # the daemon's tick
    autopilot_hz: float = 250.0         # the mock's rate
    idle_s: float = 0.2                 # proof-of-life stream before OFFBOARD and arming
    idle_thrust: float = 0.05
    ramp_s: float = 1.0                 # thrust ramp after arming (the daemon's flight.ramp_s)
    hold_at_goal_s: float = 1.0
    wind: bool = False
    sensor_noise: bool = False
    thrust_to_weight: float | None = None   # a heavier airframe: rotor thrust scaled to this ratio
    attitude_loop_slowdown: float = 1.0     # > 1: the autopilot's attitude loop that much slower
    # what the controller is told of the obstacles: the tracker on the detections (the
    # daemon's), the truth's generative model (each obstacle's mean and covariance, or its
    # position and velocity), or the last detection taken as the mean with its noise
    predictions: Literal["tracker", "truth", "detections"] = "tracker"


@dataclass
class Flight:
    """What a simulated flight recorded, per control tick (phase 'flying' and after)."""

    t: F64
    pos_enu_m: F64
    vel_enu_m_s: F64
    armed: NDArray[np.bool_]
    sp_q_enu_flu: F64
    sp_thrust: F64
    fallback: list[str]
    step_ms: F64
    ref_enu_m: F64
    obstacles: dict[str, tuple[F64, F64, float]]
    score: Score
    goal_time_s: float | None
    wall_s: float
    sim_speed_x: float
    tilt_bound_rad: float
    thrust_cap: float
    events: list[Event] = field(default_factory=list)  # the mock autopilot's
    boundary_ticks: int = 0        # ticks with a plan on an obstacle's tightened boundary
    rows_tight: int = 0            # tight (active) half-space stages whose time fell in the flight
    rows_violated: int = 0         # ... of them, the true obstacle beyond the un-tightened boundary
    hard_limited: int = 0          # ticks whose command the hard speed/box limits clipped
    risk_spent: float = 0.0        # risk = flight: the controller's expected collision steps at the end

    def command_stats(self) -> dict[str, float]:
        """The smoothness figures of issue 10 over the flying ticks: the turn of the tilt
        setpoint (body z axis) between consecutive ticks, the combined tilt, time on the
        tilt bound, the normalized thrust."""
        z = np.array([frames.body_z_enu(q) for q in self.sp_q_enu_flu])
        if len(z) < 2:
            return {}
        turn = np.degrees(np.arccos(np.clip(np.sum(z[1:] * z[:-1], axis=1), -1.0, 1.0)))
        tilt = np.degrees(np.arccos(np.clip(z[:, 2], -1.0, 1.0)))
        bound = math.degrees(self.tilt_bound_rad)
        axes = np.degrees(np.array([euler_zxy_from_quat(q)[:2] for q in self.sp_q_enu_flu]))
        return {
            "turn_deg_p50": round(float(np.percentile(turn, 50)), 3),
            "turn_deg_p99": round(float(np.percentile(turn, 99)), 3),
            "turn_deg_max": round(float(turn.max()), 3),
            "tilt_deg_max": round(float(tilt.max()), 3),
            "tilt_on_bound_pct": round(100.0 * float(np.mean(tilt > bound - 0.5)), 2),
            "axis_on_bound_pct": round(100.0 * float(np.mean(np.abs(axes).max(axis=1) > bound - 0.5)), 2),
            "thrust_p99": round(float(np.percentile(self.sp_thrust, 99)), 4),
            "thrust_max": round(float(self.sp_thrust.max()), 4),
            "thrust_on_cap_pct": round(100.0 * float(np.mean(self.sp_thrust > self.thrust_cap - 1e-3)), 2),
        }

    def summary(self) -> dict[str, Any]:
        s = self.score
        return {"goal_reached": s.goal_reached, "goal_time_s": self.goal_time_s, "collisions": s.collisions,
                "collision_events": s.collision_events, "min_clearance_m": round(s.min_clearance_m, 3),
                "max_speed_m_s": round(s.max_speed_m_s, 3),
                "height_lost_m": round(self.height_lost_m(), 3),
                "fallbacks": int(sum(f != "none" for f in self.fallback)),
                "step_ms_p50": round(float(np.median(self.step_ms)), 3) if len(self.step_ms) else None,
                "step_ms_p99": round(float(np.percentile(self.step_ms, 99)), 3) if len(self.step_ms) else None,
                "sim_speed_x": round(self.sim_speed_x, 2), "boundary_ticks": self.boundary_ticks,
                "rows_tight": self.rows_tight, "rows_violated": self.rows_violated,
                "hard_limited": self.hard_limited, "risk_spent": round(self.risk_spent, 5),
                **self.command_stats()}

    def height_lost_m(self) -> float:
        """The height lost: the most the vehicle was below the reference once it had first
        reached the cruise altitude (the highest reference), in m (positive: below)."""
        if not len(self.t):
            return float("nan")
        ref_z = self.ref_enu_m[:, 2]
        err = ref_z - self.pos_enu_m[:, 2]
        reached = np.nonzero((ref_z >= ref_z.max() - 0.05) & (np.abs(err) < 0.5))[0]
        if not len(reached):
            return float("inf")
        return float(np.max(err[reached[0]:]))


def airframe_for(sc: Scenario, opts: SimOptions) -> Scenario:
    """The scenario's vehicle, made heavier (a payload) to a thrust-to-weight ratio."""
    if opts.thrust_to_weight is None:
        return sc
    v = sc.vehicle
    rotor = opts.thrust_to_weight * v.mass_kg * 9.80665 / 4.0
    return replace(sc, vehicle=replace(v, rotor_max_thrust_n=rotor))


def _state(ap: Autopilot) -> VehicleState:
    """What the daemon's link builds from LOCAL_POSITION_NED and ATTITUDE_QUATERNION."""
    tel = ap.telemetry()
    pos = frames.local_ned_to_world_enu(tel.pos_ned_m, tuple(ap.origin_enu_m))  # type: ignore[arg-type]
    return VehicleState(tel.t, pos, frames.ned_to_enu(tel.vel_ned_m_s), frames.q_ned_frd_to_enu_flu(tel.q_ned_frd),
                        frames.frd_to_flu(tel.rates_frd_rad_s), tel.armed, tel.mode.px4_name,
                        tel.landed_state == 1)


def _send(ap: Autopilot, sp: Setpoint) -> None:
    ap.on_attitude_target(frames.q_enu_flu_to_ned_frd(sp.q_enu_flu), sp.thrust_normalized, 7)


def fly(sc: Scenario, ctl_cfg: ControllerConfig | None = None, opts: SimOptions | None = None,
        tracker_cfg: TrackerConfig | None = None) -> Flight:
    """One simulated flight of the scenario, deterministic for opts.seed."""
    opts = opts or SimOptions()
    true_sc = airframe_for(sc, opts)
    ap = Autopilot(true_sc, seed=opts.seed, rate_hz=opts.autopilot_hz, wind=opts.wind, sensor_noise=opts.sensor_noise)
    if opts.attitude_loop_slowdown != 1.0:  # PX4's own knob: the attitude loop's P gains
        for name in ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P"):
            ap.params[name] = float(ap.params[name]) / opts.attitude_loop_slowdown
    # the daemon reads MPC_THR_HOVER before it builds the controller
    cfg = replace(controller_for_scenario(sc, base=ctl_cfg), hover_thrust_normalized=float(ap.params["MPC_THR_HOVER"]))
    world = ObstacleWorld(sc.obstacles, opts.seed, t0=0.0)
    detector = Detector(sc.detector, opts.seed + 7919, t0=0.0)
    tracker = ObstacleTracker(tracker_cfg)
    n_sub = max(1, int(round(opts.autopilot_hz / opts.control_hz)))
    yaw0 = sc.vehicle.start_yaw_enu_rad
    level = Setpoint(np.array([math.cos(yaw0 / 2), 0.0, 0.0, math.sin(yaw0 / 2)]), 0.0, opts.idle_thrust)

    rec: dict[str, list[Any]] = {k: [] for k in ("t", "pos", "vel", "armed", "q", "thr", "fb", "ms", "ref")}
    otruth: dict[str, list[tuple[float, float, float]]] = {o.id: [] for o in sc.obstacles}
    radii = {o.id: o.radius_m for o in sc.obstacles}
    ctl: SmpcController | None = None
    mission: Mission | None = None
    t_arm = None
    goal_t: float | None = None
    last_det: dict[str, Detection] = {}
    boundary_ticks = hard_limited = 0
    risk_spent = 0.0
    tight_rows: list[tuple[float, str, float, float, float]] = []  # (stage time, id, a_x, a_y, b)
    wall0 = time.perf_counter()
    while ap.t < opts.seconds:
        t = ap.t
        world.advance(t)
        if detector.due(t):
            detector.measure(t, world)
        for sd in detector.release(t):
            det = Detection(sd.obstacle_id, sd.stamp, sd.position_enu_m, sd.radius_m, sd.covariance_m2)
            tracker.update(det)
            last_det[sd.obstacle_id] = det
        for oid, pos, _r, _v in world.truth():
            otruth[oid].append((t, float(pos[0]), float(pos[1])))
        st = _state(ap)
        if t_arm is None:
            _send(ap, level)
            if t >= opts.idle_s:
                ap.command(176, (1, 6, 0))      # DO_SET_MODE OFFBOARD
                if ap.command(400, (1,)) == 0:  # arm
                    t_arm = t
                    mission = Mission(sc.mission, st.pos_enu_m)
                    ctl = SmpcController(cfg, mission)
        else:
            assert ctl is not None and mission is not None
            preds = _predictions(opts.predictions, t, ctl.stage_offsets_s, tracker, world, last_det)
            t0 = time.perf_counter()
            res = ctl.step(t, st, preds)
            if res.rows is not None and (res.rows.tight.any() or res.rows.inside.any()):
                boundary_ticks += 1
                r = res.rows
                for i, k in zip(*np.nonzero(r.tight), strict=True):
                    tight_rows.append((t + (k + 1) * cfg.mpc_dt_s, r.ids[i], float(r.normals[i, k, 0]),
                                       float(r.normals[i, k, 1]), float(r.offsets_m[i, k])))
            ms = (time.perf_counter() - t0) * 1e3
            sp = res.setpoint
            f = min(1.0, (t - t_arm) / opts.ramp_s) if opts.ramp_s > 0 else 1.0
            if f < 1.0:
                ramped = opts.idle_thrust + f * (sp.thrust_normalized - opts.idle_thrust)
                sp = Setpoint(sp.q_enu_flu, sp.thrust_n, ramped)
            _send(ap, sp)
            d = res.diagnostics
            true = ap.true_state
            rec["t"].append(t)
            rec["pos"].append(true.pos_enu_m.copy())
            rec["vel"].append(true.vel_enu_m_s.copy())
            rec["armed"].append(ap.armed)
            rec["q"].append(sp.q_enu_flu.copy())
            rec["thr"].append(sp.thrust_normalized)
            rec["fb"].append(d.fallback)
            hard_limited += bool(d.hard_limit)
            risk_spent = d.risk_spent
            rec["ms"].append(ms)
            rec["ref"].append(d.reference_enu_m)
            if goal_t is None and d.progress_s >= mission.duration_s - 1e-6 and mission.at_goal(st.pos_enu_m):
                goal_t = t - t_arm
            if goal_t is not None and t - t_arm >= goal_t + opts.hold_at_goal_s:
                break
        for _ in range(n_sub):
            ap.step()
    wall = time.perf_counter() - wall0
    obstacles = {oid: (np.array([r[0] for r in rows]), np.array([r[1:] for r in rows]), radii[oid])
                 for oid, rows in otruth.items() if rows}
    t_arr = np.asarray(rec["t"])
    pos = np.asarray(rec["pos"]).reshape(-1, 3)
    vel = np.asarray(rec["vel"]).reshape(-1, 3)
    armed = np.asarray(rec["armed"], dtype=bool)
    goal = np.asarray(mission.goal_enu_m if mission is not None else sc.mission.waypoints_enu_m[-1])
    score = score_tracks(t_arr, pos, armed, obstacles, goal, sc.mission.goal_tolerance_m,
                         np.linalg.norm(vel, axis=1) if len(vel) else None)
    tilt = cfg.bounds.max_tilt_rad
    n_tight, n_viol = row_validity(tight_rows, obstacles, cfg.obstacles.r_safe_m, t_end=ap.t)
    return Flight(t_arr, pos, vel, armed, np.asarray(rec["q"]).reshape(-1, 4), np.asarray(rec["thr"]), rec["fb"],
                  np.asarray(rec["ms"]), np.asarray(rec["ref"]).reshape(-1, 3), obstacles, score, goal_t, wall,
                  ap.t / wall if wall > 0 else float("inf"), tilt, cfg.bounds.max_thrust_normalized,
                  list(ap.counters.events), boundary_ticks, n_tight, n_viol, hard_limited, risk_spent)


def row_validity(rows: list[tuple[float, str, float, float, float]],
                 obstacles: dict[str, tuple[F64, F64, float]], r_safe_m: float, t_end: float) -> tuple[int, int]:
    """Of the tight half-space stages a' p >= b (eq. 8, tightened for delta), how many the
    true obstacle, at that stage's time, violated: a' o_true > b - (r_obs + r_safe), which is
    the event the chance constraint bounds by delta for a plan on the boundary. Stage times
    after the flight are left out."""
    n_tight = n_viol = 0
    for t_k, oid, ax, ay, b in rows:
        if t_k > t_end or oid not in obstacles:
            continue
        ts, xy, r = obstacles[oid]
        i = int(np.searchsorted(ts, t_k, side="right")) - 1   # zero-order hold, as the scorer
        if i < 0:
            continue
        n_tight += 1
        n_viol += int(ax * xy[i, 0] + ay * xy[i, 1] > b - (r + r_safe_m))
    return n_tight, n_viol


def _predictions(source: str, t: float, offsets: F64, tracker: ObstacleTracker, world: ObstacleWorld,
                 last_det: dict[str, Detection]) -> list[ObstaclePrediction]:
    """What the controller is told of the obstacles (SimOptions.predictions)."""
    n = len(offsets)
    if source == "tracker":
        tracker.expire(t)
        return tracker.predict(t, offsets)
    if source == "detections":
        return [ObstaclePrediction(d.obstacle_id, d.radius_m, np.tile(d.position_enu_m, (n, 1)),
                                   np.tile(d.measurement_cov_m2 if d.measurement_cov_m2 is not None
                                           else 0.04 * np.eye(2), (n, 1, 1)))
                for d in last_det.values()]
    out = []
    for ob in world.obs:
        sp = ob.spec
        if sp.motion == "gaussian":
            mean, cov = np.tile(sp.center_enu_m, (n, 1)), np.tile(np.asarray(sp.covariance_m2), (n, 1, 1))
        else:  # its true position and velocity now, carried forward
            mean = ob.pos[None, :] + offsets[:, None] * ob.vel[None, :]
            cov = np.tile(1e-4 * np.eye(2), (n, 1, 1))
        out.append(ObstaclePrediction(sp.id, sp.radius_m, mean, cov))
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="scenarios/env1.toml")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=1, help="fly seeds SEED .. SEED+N-1, one JSON line each")
    ap.add_argument("--seconds", type=float, default=90.0)
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz")
    ap.add_argument("--wind", action="store_true")
    ap.add_argument("--sensor-noise", action="store_true")
    ap.add_argument("--thrust-to-weight", type=float, help="a heavier airframe (e.g. 1.6)")
    ap.add_argument("--attitude-slowdown", type=float, default=1.0, help="attitude loop this many times slower")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a controller config key, e.g. risk.delta=0.01 or bounds.max_tilt_rad=0.5")
    ap.add_argument("--json", action="store_true")
    return ap


def controller_from_overrides(pairs: list[str]) -> ControllerConfig:
    from smpc_offboard.contracts.tomlconf import parse_override, set_dotted

    data: dict[str, Any] = {}
    for kv in pairs:
        k, v = parse_override(kv)
        set_dotted(data, k, v)
    return load_section(ControllerConfig, data, "controller", "--set")


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        sc = load_scenario(a.scenario)
        base = controller_from_overrides(a.set)
    except ConfigError as e:
        print(f"tools.sim: {e}", file=sys.stderr)
        return 2
    for seed in range(a.seed, a.seed + a.seeds):
        opts = SimOptions(seed=seed, seconds=a.seconds, control_hz=a.rate, wind=a.wind, sensor_noise=a.sensor_noise,
                          thrust_to_weight=a.thrust_to_weight, attitude_loop_slowdown=a.attitude_slowdown)
        fl = fly(sc, base, opts)
        out = {"scenario": sc.name, "seed": seed, **fl.summary()}
        if a.json:
            print(json.dumps(out), flush=True)
        else:
            print(f"seed {seed}: " + ", ".join(f"{k} {v}" for k, v in out.items() if k not in ("scenario", "seed")),
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
