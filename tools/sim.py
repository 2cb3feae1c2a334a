"""The in-process closed-loop simulator: the daemon's parts against the mock's, no sockets.

`python -m tools.sim [SCENARIO] [--seed N] [--seconds S] [--set KEY=VALUE ...] [--json]`

The mock vehicle's plant and autopilot (the full nonlinear rigid-body dynamics, rotor lag,
PX4's modes and proof of life) step at their own rate; `mock_vehicle.world`'s obstacles and
detector feed the real `ObstacleTracker`; the real `SmpcController` runs at the daemon's
control rate inside the daemon's own tick policy (`smpc_offboard.app.policy`), and its setpoint
goes to the autopilot through `smpc_offboard.core.frames`, as the daemon's loop sends it. The
flight procedure is the daemon's own (`smpc_offboard.app.procedure`, stepped at the daemon's
20 Hz): the pre-arm checks, the idle stream, OFFBOARD and arming confirmed, the thrust ramp,
the mission with the feed-silence slowdown and the no-progress hold (exit 4), the hold at the
goal, then Hold (the landing only with `--set flight.land=true`); each flight says its exit
code and reason. Time is simulated (deterministic for a seed). Collisions are counted by
`tools.scoring.score_tracks`, the scorer of the loopback demo.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.autopilot import Autopilot
from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.app.config import FlightConfig, LoopConfig, controller_for_scenario
from smpc_offboard.app.fleet import FleetSide
from smpc_offboard.app.policy import ActiveFlight, TickInput, TickOutput, TickPolicy
from smpc_offboard.app.procedure import Phase, Procedure, ProcedureInput, Reply, mavlink_command, phase_event
from smpc_offboard.app.runner import ProcedureRunner
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.scenario import Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError, load_section, with_overrides
from smpc_offboard.contracts.types import Detection, ObstaclePrediction, Setpoint, VehiclePlan, VehicleState
from smpc_offboard.core import frames
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.control.controller import SmpcController, StepResult
from smpc_offboard.core.control.guide import GuidePath
from smpc_offboard.core.frames import euler_zxy_from_quat
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from tools.scoring import Score, score_tracks

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class SimOptions:
    seed: int = 0
    seconds: float = 90.0               # simulated time limit
    control_hz: float = 50.0            # the daemon's tick (loop.rate_hz)
    autopilot_hz: float = 250.0         # the mock's rate
    # the daemon's procedure and loop: FlightConfig() without the landing (the flight ends in
    # Hold after flight.hold_at_goal_s: a landing is the autopilot's, and costs simulated time);
    # flight.arm and flight.shadow are not the simulator's (it has no pilot): it flies "auto"
    flight: FlightConfig | None = None
    loop: LoopConfig | None = None
    # the FlightConfig's keys by their old names here (None: the FlightConfig's own):
    idle_s: float | None = None         # flight.proof_of_life_s (>= 1 s, as the daemon)
    idle_thrust: float | None = None    # flight.idle_thrust
    ramp_s: float | None = None         # flight.ramp_s
    hold_at_goal_s: float | None = None  # flight.hold_at_goal_s
    wind: bool = False
    sensor_noise: bool = False
    thrust_to_weight: float | None = None   # a heavier airframe: rotor thrust scaled to this ratio
    attitude_loop_slowdown: float = 1.0     # > 1: the autopilot's attitude loop that much slower
    # what the controller is told of the obstacles: the tracker on the detections (the
    # daemon's), the truth's generative model (each obstacle's mean and covariance, or its
    # position and velocity), or the last detection taken as the mean with its noise
    predictions: Literal["tracker", "truth", "detections"] = "tracker"


SIM_FLIGHT = replace(FlightConfig(), land=False)


def flight_config(opts: SimOptions) -> FlightConfig:
    """The procedure's config for a simulated flight (ConfigError names a bad key)."""
    old = {"proof_of_life_s": opts.idle_s, "idle_thrust": opts.idle_thrust, "ramp_s": opts.ramp_s,
           "hold_at_goal_s": opts.hold_at_goal_s}
    given = {k: v for k, v in old.items() if v is not None}
    base = opts.flight or SIM_FLIGHT
    return with_overrides(base, given, "SimOptions") if given else base


def loop_config(opts: SimOptions) -> LoopConfig:
    base = opts.loop or LoopConfig()
    return base if base.rate_hz == opts.control_hz else with_overrides(base, {"rate_hz": opts.control_hz}, "SimOptions")


@dataclass
class FlightRecord:
    """What a simulated flight recorded, per control tick the controller ran in (phases flying
    and holding), and how the daemon's procedure ended it."""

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
    exit_code: int | None = None   # the daemon's exit code for this flight (None: the simulated time ran out)
    cpu_s: float = 0.0             # this process's CPU seconds over the same loop as wall_s
    exit_reason: str = ""
    phase_end: str = ""            # the procedure's phase at the end
    daemon_events: list[Event] = field(default_factory=list)  # the procedure's and the tick policy's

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
                "exit_code": self.exit_code, "exit_reason": self.exit_reason, "phase_end": self.phase_end,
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


def estimated_state(ap: Autopilot) -> VehicleState:
    """What the daemon's link builds from LOCAL_POSITION_NED and ATTITUDE_QUATERNION."""
    tel = ap.telemetry()
    pos = frames.local_ned_to_world_enu(tel.pos_ned_m, tuple(ap.origin_enu_m))  # type: ignore[arg-type]
    return VehicleState(tel.t, pos, frames.ned_to_enu(tel.vel_ned_m_s), frames.q_ned_frd_to_enu_flu(tel.q_ned_frd),
                        frames.frd_to_flu(tel.rates_frd_rad_s), tel.armed, tel.mode.px4_name,
                        tel.landed_state == 1)


def send_setpoint(ap: Autopilot, sp: Setpoint) -> None:
    """SET_ATTITUDE_TARGET as the control loop sends it (loop.py): FRD rates with type_mask 0
    when the setpoint has them, else 7 (body rates ignored)."""
    rates = None if sp.rates_flu_rad_s is None else frames.flu_to_frd(sp.rates_flu_rad_s)
    ap.on_attitude_target(frames.q_enu_flu_to_ned_frd(sp.q_enu_flu), sp.thrust_normalized,
                          7 if rates is None else 0, rates)


class DaemonSide:
    """The daemon's procedure (app.procedure) and tick policy (app.policy) on the mock's
    autopilot: inputs as the daemon's link and loop gather them, commands and setpoints
    carried out as they carry them out; time is the simulated time (t_mono = t_wall)."""

    def __init__(self, sc: Scenario, ctl_cfg: ControllerConfig, fcfg: FlightConfig, lcfg: LoopConfig,
                 fleet: FleetSide | None = None) -> None:
        self.sc, self.ctl_cfg = sc, ctl_cfg
        self.policy = TickPolicy(lcfg, fcfg, ctl_cfg.hover_thrust_normalized, ctl_cfg.params.hover_thrust_n,
                                 fleet=fleet)
        self.procedure = Procedure(fcfg)
        self.phase = Phase.CONNECTING
        self.events: list[Event] = []
        self.goal = self.no_progress = False
        self.hold_reason = ""
        self.left_offboard: str | None = None
        self.guide: GuidePath | None = None   # planned at a tick's request, followed from the next tick
        self.guide_previous: GuidePath | None = None
        self.t_start: float | None = None   # the flight's start: arming
        self.goal_t: float | None = None    # the first tick at the goal, from arming
        self.last_step_ms = math.nan
        self.next_step_t = 0.0              # the procedure's 20 Hz, as the daemon's runner steps it ...
        self.woken = False                  # ... and at once when a tick latched a flag

    def due(self, t: float) -> bool:
        """Whether the procedure steps at this tick (the runner's period, or woken by a flag)."""
        if not (self.woken or t >= self.next_step_t - 1e-9):
            return False
        self.woken = False
        while self.next_step_t <= t + 1e-9:
            self.next_step_t += 1.0 / ProcedureRunner.RATE_HZ
        return True

    def set_phase(self, t: float, p: Phase, why: str = "") -> None:
        e = phase_event(t, self.phase, p, why)
        if e is not None:
            self.events.append(e)
        self.phase = p

    def step_procedure(self, ap: Autopilot, t: float, st: VehicleState, has_feed: bool, tracks: int) -> bool:
        """One step of the procedure, its commands carried out on the autopilot (and the
        procedure stepped again with the reply, as the daemon's runner does); True when over."""
        reply: Reply | None = None
        while True:
            # the HEARTBEAT's mode and armed flag now (a command of this step acts at once on the mock);
            # no ESTIMATOR_STATUS and SYS_STATUS in the simulator
            inp = ProcedureInput(t, t, st, 0.0, ap.mode.px4_name, ap.armed, int(ap.land.state), None, None, has_feed,
                                 tracks, reply, self.goal, self.no_progress, self.left_offboard, False,
                                 self.hold_reason)
            out = self.procedure.step(inp)
            self.events.extend(out.events)
            if out.start_flight is not None:
                self.start_flight(t, out.start_flight.state, out.start_flight.ramp_start_mono)
            for p, why in out.moves:
                self.set_phase(t, p, why)
            if out.ending is not None:
                return True
            if out.command is None:
                return False
            cmd, params = mavlink_command(out.command)
            reply = Reply(ap.command(cmd, params))

    def start_flight(self, t: float, st: VehicleState, ramp_start: float | None) -> None:
        mission = Mission(self.sc.mission, st.pos_enu_m)
        self.policy.start_flight(ActiveFlight(mission, SmpcController(self.ctl_cfg, mission), ramp_start, t))
        self.goal = self.no_progress = False
        self.hold_reason, self.left_offboard, self.guide, self.guide_previous = "", None, None, None
        self.t_start = t

    def tick(self, t: float, st: VehicleState, ap: Autopilot, preds: list[ObstaclePrediction],
             feed_age_s: float | None, neighbours: Sequence[VehiclePlan] = ()) -> TickOutput:
        """The control loop's tick (loop.py's tick_once): the policy, its phase and flags."""
        t0 = time.perf_counter()
        guide, self.guide = self.guide, None
        out = self.policy.tick(TickInput(t, t, self.phase, st, 0.0, ap.mode.px4_name, int(ap.land.state), preds,
                                         feed_age_s, False, self.last_step_ms, guide, neighbours))
        if out.result is not None:
            self.last_step_ms = (time.perf_counter() - t0) * 1e3
        fl = self.policy.flight
        if out.guide_request is not None and fl is not None:
            # the daemon's worker plans it beside the loop and hands it to a later tick: here, the next
            self.guide = self.guide_previous = fl.controller.plan_guide(out.guide_request, self.guide_previous)
        self.events.extend(out.events)
        if out.phase is not None:
            self.set_phase(t, out.phase, out.reason)
            if out.phase is Phase.PASSIVE and self.left_offboard is None:
                self.left_offboard, self.woken = out.reason, True
        if out.goal_reached and not self.goal:
            self.goal = self.woken = True
            assert self.t_start is not None
            self.goal_t = t - self.t_start
        if out.no_progress and not self.no_progress:
            self.no_progress = self.woken = True
            self.hold_reason = out.reason
        return out


class _Record:
    """The flight's ticks (those the controller ran in), the plan rows on a boundary, counters."""

    def __init__(self) -> None:
        self.rows: dict[str, list[Any]] = {k: [] for k in ("t", "pos", "vel", "armed", "q", "thr", "fb", "ms", "ref")}
        self.tight: list[tuple[float, str, float, float, float]] = []  # (stage time, id, a_x, a_y, b)
        self.boundary_ticks = self.hard_limited = 0
        self.risk_spent = 0.0

    def add(self, t: float, ap: Autopilot, sp: Setpoint, res: StepResult, ms: float, mpc_dt_s: float) -> None:
        r, d, rec = res.rows, res.diagnostics, self.rows
        if r is not None and (r.tight.any() or r.inside.any()):
            self.boundary_ticks += 1
            for i, k in zip(*np.nonzero(r.tight), strict=True):
                self.tight.append((t + (k + 1) * mpc_dt_s, r.ids[i], float(r.normals[i, k, 0]),
                                   float(r.normals[i, k, 1]), float(r.offsets_m[i, k])))
        true = ap.true_state
        rec["t"].append(t)
        rec["pos"].append(true.pos_enu_m.copy())
        rec["vel"].append(true.vel_enu_m_s.copy())
        rec["armed"].append(ap.armed)
        rec["q"].append(sp.q_enu_flu.copy())
        rec["thr"].append(sp.thrust_normalized)
        rec["fb"].append(d.fallback)
        self.hard_limited += bool(d.hard_limit)
        self.risk_spent = d.risk_spent
        rec["ms"].append(ms)
        rec["ref"].append(d.reference_enu_m)


def fly(sc: Scenario, ctl_cfg: ControllerConfig | None = None, opts: SimOptions | None = None,
        tracker_cfg: TrackerConfig | None = None) -> FlightRecord:
    """One simulated flight of the scenario, flown by the daemon's procedure and tick policy,
    deterministic for opts.seed."""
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
    side = DaemonSide(sc, cfg, flight_config(opts), loop_config(opts))
    n_sub = max(1, int(round(opts.autopilot_hz / opts.control_hz)))
    otruth: dict[str, list[tuple[float, float, float]]] = {o.id: [] for o in sc.obstacles}
    last_det: dict[str, Detection] = {}
    last_accept: float | None = None   # the feed's last accepted detection (its silence slows the mission)
    has_feed = bool(sc.obstacles)      # a world without obstacles flies as the daemon with --no-zenoh
    rec = _Record()
    wall0, cpu0_s = time.perf_counter(), time.process_time()
    while ap.t < opts.seconds:
        t = ap.t
        world.advance(t)
        for det in detector.detections(t, world):
            if tracker.update(det):
                last_accept = t
            last_det[det.obstacle_id] = det
        for oid, pos, _r, _v in world.truth():
            otruth[oid].append((t, float(pos[0]), float(pos[1])))
        st = estimated_state(ap)
        # the feed's tracks, for the pre-arm wait: the obstacles detected so far (the tracker's own
        # count would do, but tools.bench_sim replays flights with the tracker's updates skipped)
        if side.due(t) and side.step_procedure(ap, t, st, has_feed, len(last_det)):
            break
        fl = side.policy.flight
        preds: list[ObstaclePrediction] = []
        if fl is not None and side.phase.controlling:
            preds = _predictions(opts.predictions, t, fl.controller.stage_offsets_s, tracker, world, last_det)
        feed_age = t - last_accept if preds and last_accept is not None else None
        out = side.tick(t, st, ap, preds, feed_age)
        if out.setpoint is not None:
            send_setpoint(ap, out.setpoint)
            if out.result is not None:
                rec.add(t, ap, out.setpoint, out.result, side.last_step_ms, cfg.mpc_dt_s)
        for _ in range(n_sub):
            ap.step()
    return _flight(sc, cfg, ap, side, rec, otruth, time.perf_counter() - wall0, time.process_time() - cpu0_s)


def _flight(sc: Scenario, cfg: ControllerConfig, ap: Autopilot, side: DaemonSide, rec: _Record,
            otruth: dict[str, list[tuple[float, float, float]]], wall: float, cpu_s: float) -> FlightRecord:
    """The recorded flight, scored."""
    radii = {o.id: o.radius_m for o in sc.obstacles}
    obstacles = {oid: (np.array([r[0] for r in rows]), np.array([r[1:] for r in rows]), radii[oid])
                 for oid, rows in otruth.items() if rows}
    r = rec.rows
    t_arr = np.asarray(r["t"])
    pos = np.asarray(r["pos"]).reshape(-1, 3)
    vel = np.asarray(r["vel"]).reshape(-1, 3)
    armed = np.asarray(r["armed"], dtype=bool)
    fl = side.policy.flight
    goal = np.asarray(fl.mission.goal_enu_m if fl is not None else sc.mission.waypoints_enu_m[-1])
    score = score_tracks(t_arr, pos, armed, obstacles, goal, sc.mission.goal_tolerance_m,
                         np.linalg.norm(vel, axis=1) if len(vel) else None)
    n_tight, n_viol = row_validity(rec.tight, obstacles, cfg.obstacles.r_safe_m, t_end=ap.t)
    end = side.procedure.ending
    return FlightRecord(t_arr, pos, vel, armed, np.asarray(r["q"]).reshape(-1, 4), np.asarray(r["thr"]), r["fb"],
                  np.asarray(r["ms"]), np.asarray(r["ref"]).reshape(-1, 3), obstacles, score, side.goal_t, wall,
                  ap.t / wall if wall > 0 else float("inf"), cfg.bounds.max_tilt_rad, cfg.bounds.max_thrust_normalized,
                  events=list(ap.counters.events), boundary_ticks=rec.boundary_ticks, rows_tight=n_tight,
                  rows_violated=n_viol, hard_limited=rec.hard_limited, risk_spent=rec.risk_spent,
                  exit_code=end.code if end is not None else None, cpu_s=cpu_s,
                  exit_reason=end.reason if end is not None else f"the simulated time ran out at {ap.t:.1f} s",
                  phase_end=side.phase.value, daemon_events=side.events)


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
                    help="a controller config key, e.g. risk.delta=0.01 or bounds.max_tilt_rad=0.5, or a "
                         "flight.* key of the daemon's procedure, e.g. flight.no_progress_timeout_s=10")
    ap.add_argument("--json", action="store_true")
    return ap


def controller_from_overrides(pairs: list[str]) -> ControllerConfig:
    from smpc_offboard.contracts.tomlconf import parse_override, set_dotted

    data: dict[str, Any] = {}
    for kv in pairs:
        k, v = parse_override(kv)
        set_dotted(data, k, v)
    return load_section(ControllerConfig, data, "controller", "--set")


def split_overrides(pairs: list[str]) -> tuple[list[str], FlightConfig]:
    """(the controller's KEY=VALUE pairs, the flight config with the flight.* ones set)."""
    from smpc_offboard.contracts.tomlconf import parse_override

    flight = {k.removeprefix("flight."): v for k, v in map(parse_override, pairs) if k.startswith("flight.")}
    rest = [kv for kv in pairs if not kv.strip().startswith("flight.")]
    return rest, with_overrides(SIM_FLIGHT, flight, "--set flight") if flight else SIM_FLIGHT


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        sc = load_scenario(a.scenario)
        ctl_pairs, flight = split_overrides(a.set)
        base = controller_from_overrides(ctl_pairs)
    except ConfigError as e:
        print(f"tools.sim: {e}", file=sys.stderr)
        return 2
    for seed in range(a.seed, a.seed + a.seeds):
        opts = SimOptions(seed=seed, seconds=a.seconds, control_hz=a.rate, wind=a.wind, sensor_noise=a.sensor_noise,
                          thrust_to_weight=a.thrust_to_weight, attitude_loop_slowdown=a.attitude_slowdown,
                          flight=flight)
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
