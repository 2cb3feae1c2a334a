"""The in-process simulator flies a fleet: N vehicles, one daemon side each, one world, plans
over a modelled network.

    python -m tools.fleet_sim [SCENARIO] [--vehicles N] [--delay S] [--loss P] [--seed K] [--seeds M]
        [--non-cooperating C] [--solo] [--no-obstacles] [--set KEY=VALUE ...] [--json]

The antipodal swap (issue 29): vehicle i starts on a circle (radius `circle_radius_m` about
`centre_enu_m`, at angle 2 pi (i + angle_offset_steps) / N) and flies to the opposite point,
all at one height. Each vehicle is the mock's autopilot and plant (tools.sim's), flown by the
daemon's own procedure and tick policy (tools.sim.DaemonSide) with its own FleetSide: the
tracking error, the plans at fleet.plan_hz, the neighbours' predictions. The world is the
scenario's obstacles (or none); one detector measures them, and the vehicles that do not
cooperate as moving cylinders (`non_cooperating`: the last C vehicles publish no plan and
take none, flying their missions among the obstacles alone), into one tracker whose
predictions every vehicle gets (a vehicle never sees itself). Plans go out encoded
(contracts.wire, plan/2), are decoded once, and reach every other vehicle's io.fleet.PlanFeed
(the daemon's: plausibility, latest per vehicle, stale ones dropped) `delay_s` later unless
lost (each copy with probability `loss`, independently); deterministic for a seed. The fleet
lands (flight.land, the daemon's default): a vehicle is scored while armed. Collisions: with
obstacles per vehicle as tools.sim (tools.scoring.score_tracks), vehicle against vehicle by
tools.scoring.score_pairs at 10 Hz (centres closer than the two radii). `solo` flies each
vehicle of the swap alone in the same world: its reference time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mock_vehicle.autopilot import Autopilot
from mock_vehicle.world import Detector, ObstacleWorld
from smpc_offboard.app.config import FleetConfig, controller_for_scenario
from smpc_offboard.app.fleet import FleetSide
from smpc_offboard.contracts import wire
from smpc_offboard.contracts.scenario import MissionSpec, Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError, spec, with_overrides
from smpc_offboard.contracts.types import ObstaclePrediction, VehiclePlan
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.fleet import PlanFeed
from tools.scoring import PairScore, Score, score_pairs, score_tracks
from tools.sim import DaemonSide, SimOptions, estimated_state, flight_config, loop_config, send_setpoint

F64 = NDArray[np.float64]
T0 = 1000.0   # the fleet's clock at the start (a plan's stamp must be positive)


@dataclass(frozen=True)
class FleetOptions:
    vehicles: int = spec(4, ge=1, le=64, doc="vehicles of the swap")
    circle_radius_m: float = spec(32.0, gt=0.0, doc="the swap's circle")
    centre_enu_m: tuple[float, float] = spec((5.0, 25.0), doc="its centre (env1's middle obstacle)")
    angle_offset_steps: float = spec(0.5, doc="vehicle i at angle 2 pi (i + this) / N (0.5: none on env1's axis)")
    altitude_m: float = spec(10.0, gt=0.0, doc="everyone's height")
    speed_m_s: float = spec(3.0, gt=0.0, doc="the missions' speed")
    delay_s: float = spec(0.3, ge=0.0, le=10.0, doc="each plan reaches the others this late")
    loss: float = spec(0.2, ge=0.0, le=1.0, doc="each copy of a plan is lost with this probability")
    non_cooperating: int = spec(0, ge=0, doc="the last this many vehicles publish nothing and take nothing")
    solo: bool = spec(False, doc="fly each vehicle alone in the same world (the reference times)")
    obstacles: bool = spec(True, doc="the scenario's obstacles (false: the swap in free space)")
    land: bool = spec(True, doc="each vehicle lands at its goal (the daemon's default)")
    config: FleetConfig = spec(FleetConfig(), doc="each daemon's [fleet] table")

    def __post_init__(self) -> None:
        if self.non_cooperating > self.vehicles:
            raise ConfigError([("non_cooperating", f"{self.non_cooperating} > vehicles {self.vehicles}")])


def swap_scenarios(world: Scenario, f: FleetOptions) -> list[Scenario]:
    """Each vehicle's scenario: the world's, its start on the circle (facing the goal) and a
    line at altitude_m to the opposite point."""
    out = []
    c = np.asarray(f.centre_enu_m, float)
    for i in range(f.vehicles):
        a = 2.0 * math.pi * (i + f.angle_offset_steps) / f.vehicles
        start = c + f.circle_radius_m * np.array([math.cos(a), math.sin(a)])
        goal = 2.0 * c - start
        yaw = math.atan2(*(goal - start)[::-1])
        mission = MissionSpec(kind="line", waypoints_enu_m=((float(start[0]), float(start[1]), f.altitude_m),
                                                            (float(goal[0]), float(goal[1]), f.altitude_m)),
                              speed_m_s=f.speed_m_s, goal_tolerance_m=world.mission.goal_tolerance_m)
        vehicle = replace(world.vehicle, start_enu_m=(float(start[0]), float(start[1]), 0.0), start_yaw_enu_rad=yaw)
        out.append(replace(world, mission=mission, vehicle=vehicle,
                           obstacles=world.obstacles if f.obstacles else ()))
    return out


class PlanNetwork:
    """Plans between the vehicles: each copy delivered delay_s after it was sent unless lost
    (probability `loss`, independently per copy). Seeded; FIFO (one delay for all)."""

    def __init__(self, delay_s: float, loss: float, seed: int) -> None:
        self.delay_s, self.loss = delay_s, loss
        self.rng = np.random.default_rng(seed)
        self.queue: deque[tuple[float, int, VehiclePlan]] = deque()
        self.sent = self.lost = self.delivered = self.bytes = 0

    def send(self, t: float, payload: bytes, receivers: list[int]) -> None:
        """A plan on the wire (its encoding, decoded once: what every receiver would decode)."""
        plan = wire.decode_plan(payload)
        self.bytes += len(payload)
        for j in receivers:
            self.sent += 1
            if self.loss > 0.0 and self.rng.random() < self.loss:
                self.lost += 1
                continue
            self.queue.append((t + self.delay_s, j, plan))

    def due(self, t: float) -> list[tuple[int, VehiclePlan]]:
        out = []
        while self.queue and self.queue[0][0] <= t + 1e-9:
            _, j, plan = self.queue.popleft()
            out.append((j, plan))
        self.delivered += len(out)
        return out


class _Seen:
    """The world the detector measures: the obstacles and the vehicles that do not cooperate
    (cylinders of their radius at their true position, moving at their true velocity)."""

    def __init__(self, world: ObstacleWorld, rogues: list[tuple[str, Autopilot, float]]) -> None:
        self.world, self.rogues = world, rogues

    def truth(self) -> list[tuple[str, F64, float, F64]]:
        out = self.world.truth()
        for did, ap, r in self.rogues:
            s = ap.true_state
            if ap.armed:
                out.append((did, s.pos_enu_m[:2].copy(), r, s.vel_enu_m_s[:2].copy()))
        return out


def rogue_id(i: int) -> str:
    return f"v{i + 1}"   # the detector's id of a vehicle that does not cooperate


@dataclass
class _Vehicle:
    """One vehicle of the fleet: its autopilot, its daemon side, its plans' feed, its record."""

    index: int
    sc: Scenario
    ap: Autopilot
    side: DaemonSide
    plans: PlanFeed | None            # None: not cooperating
    ended: bool = False
    t: list[float] = field(default_factory=list)
    pos: list[F64] = field(default_factory=list)
    armed: list[bool] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    fallbacks: int = 0
    risk_spent: float = 0.0
    published: int = 0

    @property
    def vid(self) -> str:
        return str(self.index + 1)


@dataclass
class FleetFlight:
    """A fleet's flight: each vehicle's score (obstacles), the pairs' score, what went over the network."""

    vehicles: list[dict[str, Any]]
    pairs: PairScore
    network: dict[str, Any]
    wall_s: float
    sim_s: float

    def summary(self) -> dict[str, Any]:
        v = self.vehicles
        goals = [x["goal_time_s"] for x in v]
        ms = [x["step_ms_p99"] for x in v if x["step_ms_p99"] is not None]
        return {
            "vehicles": len(v), "goal_reached": all(x["goal_reached"] for x in v),
            "goals": sum(bool(x["goal_reached"]) for x in v), "goal_time_s": goals,
            "goal_time_max_s": max((g for g in goals if g is not None), default=None),
            "collisions": sum(x["collisions"] for x in v), "collision_events": sum(x["collision_events"] for x in v),
            "vv_collisions": self.pairs.steps, "vv_events": self.pairs.events, "vv_pairs": self.pairs.pairs,
            "min_separation_m": round(self.pairs.min_distance_m, 3),
            "min_clearance_m": round(min(x["min_clearance_m"] for x in v), 3),
            "risk_spent": [x["risk_spent"] for x in v], "exit_code": [x["exit_code"] for x in v],
            "fallbacks": sum(x["fallbacks"] for x in v), "step_ms_p99": round(max(ms), 3) if ms else None,
            "network": self.network, "sim_s": round(self.sim_s, 2), "wall_s": round(self.wall_s, 2),
            "sim_speed_x": round(self.sim_s / self.wall_s, 2) if self.wall_s > 0 else None,
            "per_vehicle": v,
        }


def fly_fleet(world: Scenario, ctl_cfg: ControllerConfig | None = None, opts: SimOptions | None = None,
              fopts: FleetOptions | None = None, tracker_cfg: TrackerConfig | None = None,
              only: list[int] | None = None) -> FleetFlight:
    """One flight of the fleet (or of the vehicles in `only`, the others absent), deterministic
    for opts.seed."""
    opts, fopts = opts or SimOptions(), fopts or FleetOptions()
    scs = swap_scenarios(world, fopts)
    active = list(range(fopts.vehicles)) if only is None else only
    fcfg, lcfg = replace(flight_config(opts), land=fopts.land), loop_config(opts)
    vs = [_make(i, scs[i], ctl_cfg, opts, fopts, fcfg, lcfg, world) for i in active]
    obstacles = scs[0].obstacles
    omap = ObstacleWorld(obstacles, opts.seed, t0=T0)
    rogues = [(rogue_id(v.index), v.ap, fopts.config.vehicle_radius_m) for v in vs if v.plans is None]
    seen = _Seen(omap, rogues if len(vs) > 1 else [])
    detector = Detector(world.detector, opts.seed + 7919, t0=T0)
    tracker = ObstacleTracker(tracker_cfg)
    net = PlanNetwork(fopts.delay_s, fopts.loss, opts.seed + 104729)
    has_feed = bool(obstacles) or bool(seen.rogues)
    n_sub = max(1, int(round(opts.autopilot_hz / opts.control_hz)))
    otruth: dict[str, list[tuple[float, float, float]]] = {o.id: [] for o in obstacles}
    last_accept: float | None = None
    offsets = vs[0].side.ctl_cfg.mpc_dt_s * np.arange(1, vs[0].side.ctl_cfg.horizon + 1, dtype=np.float64)
    wall0 = time.perf_counter()
    sim_s = 0.0
    while not all(v.ended for v in vs) and sim_s < opts.seconds:
        # the fleet's clock: a vehicle still flying (an ended one's autopilot is no longer stepped;
        # the flying ones step together)
        sim_s = next(v.ap.t for v in vs if not v.ended)
        t = T0 + sim_s
        omap.advance(t)
        for det in detector.detections(t, seen):  # type: ignore[arg-type]  # what ObstacleWorld has: truth()
            if tracker.update(det):
                last_accept = t
        for oid, pos, _r, _v in omap.truth():
            otruth[oid].append((t, float(pos[0]), float(pos[1])))
        for j, plan in net.due(t):
            feed = vs[j].plans
            if feed is not None and not vs[j].ended:   # an ended vehicle's daemon has exited
                feed.take(plan)
        tracker.expire(t)
        shared = tracker.predict(t, offsets) if tracker.tracks else []
        for v in vs:
            if not v.ended:
                _tick(v, t, shared, has_feed, last_accept, net, vs)
        for v in vs:
            if not v.ended:
                for _ in range(n_sub):
                    v.ap.step()
    wall = time.perf_counter() - wall0
    return _scored(vs, otruth, obstacles, fopts, net, wall, sim_s)


def _make(i: int, sc: Scenario, ctl_cfg: ControllerConfig | None, opts: SimOptions, fopts: FleetOptions,
          fcfg: Any, lcfg: Any, world: Scenario) -> _Vehicle:
    ap = Autopilot(sc, seed=opts.seed * 1000 + i, rate_hz=opts.autopilot_hz, wind=opts.wind,
                   sensor_noise=opts.sensor_noise)
    cfg = replace(controller_for_scenario(sc, base=ctl_cfg), hover_thrust_normalized=float(ap.params["MPC_THR_HOVER"]))
    cooperating = i < fopts.vehicles - fopts.non_cooperating
    side = FleetSide(fopts.config, str(i + 1), cfg.horizon, cfg.mpc_dt_s) if cooperating else None
    feed = None
    if cooperating:
        box = (cfg.bounds_min_enu_m, cfg.bounds_max_enu_m)
        feed = PlanFeed(None, str(i + 1), fopts.config.neighbours, box=box, wall_clock=lambda: T0 + ap.t)
    return _Vehicle(i, sc, ap, DaemonSide(sc, cfg, fcfg, lcfg, side), feed)


def _tick(v: _Vehicle, t: float, shared: list[ObstaclePrediction], has_feed: bool, last_accept: float | None,
          net: PlanNetwork, vs: list[_Vehicle]) -> None:
    """One control tick of one vehicle: the procedure when due, the policy, the plan sent."""
    st = estimated_state(v.ap)
    st = replace(st, t=t)
    tracks = len(shared)
    if v.side.due(t) and v.side.step_procedure(v.ap, t, st, has_feed, tracks):
        v.ended = True
        return
    fl = v.side.policy.flight
    preds: list[ObstaclePrediction] = []
    if fl is not None and v.side.phase.controlling:
        me = rogue_id(v.index)
        preds = [p for p in shared if p.obstacle_id != me]
    near = v.plans.plans(t) if v.plans is not None and v.side.phase.controlling else []
    feed_age = t - last_accept if preds and last_accept is not None else None
    out = v.side.tick(t, st, v.ap, preds, feed_age, near)
    if out.setpoint is not None:
        send_setpoint(v.ap, out.setpoint)
    if out.result is not None:
        v.step_ms.append(v.side.last_step_ms)
        v.fallbacks += out.result.diagnostics.fallback != "none"
        v.risk_spent = out.result.diagnostics.risk_spent
    if out.plan is not None and v.plans is not None:
        v.published += 1
        to = [k for k, u in enumerate(vs) if u is not v and u.plans is not None and not u.ended]
        net.send(t, wire.encode_plan(out.plan), to)
    v.t.append(t)
    v.pos.append(v.ap.true_state.pos_enu_m.copy())
    v.armed.append(v.ap.armed)


def _scored(vs: list[_Vehicle], otruth: dict[str, list[tuple[float, float, float]]], obstacles: Any,
            fopts: FleetOptions, net: PlanNetwork, wall: float, sim_s: float) -> FleetFlight:
    radii = {o.id: o.radius_m for o in obstacles}
    obs = {oid: (np.array([r[0] for r in rows]), np.array([r[1:] for r in rows]), radii[oid])
           for oid, rows in otruth.items() if rows}
    out = []
    for v in vs:
        t, pos, armed = np.asarray(v.t), np.asarray(v.pos).reshape(-1, 3), np.asarray(v.armed, bool)
        goal = np.asarray(v.sc.mission.waypoints_enu_m[-1])
        s: Score = score_tracks(t, pos, armed, obs, goal, v.sc.mission.goal_tolerance_m)
        end = v.side.procedure.ending
        feed = v.plans.stats_dict() if v.plans is not None else None
        out.append({"vehicle": v.vid, "cooperating": v.plans is not None, "goal_reached": v.side.goal_t is not None,
                    "goal_time_s": None if v.side.goal_t is None else round(v.side.goal_t, 2),
                    "collisions": s.collisions, "collision_events": s.collision_events,
                    "min_clearance_m": round(s.min_clearance_m, 3), "max_speed_m_s": round(s.max_speed_m_s, 3),
                    "risk_spent": round(v.risk_spent, 5), "fallbacks": v.fallbacks,
                    "step_ms_p50": round(float(np.median(v.step_ms)), 3) if v.step_ms else None,
                    "step_ms_p99": round(float(np.percentile(v.step_ms, 99)), 3) if v.step_ms else None,
                    "exit_code": end.code if end is not None else None,
                    "exit_reason": end.reason if end is not None else "the simulated time ran out",
                    "published": v.published,
                    "plans": None if feed is None else {k: feed[k] for k in ("accepted", "rejected", "out_of_order",
                                                                            "dropped_stale")}})
    pairs = _pairs(vs, fopts.config.vehicle_radius_m)
    network = {"sent": net.sent, "lost": net.lost, "delivered": net.delivered, "bytes": net.bytes}
    return FleetFlight(out, pairs, network, wall, sim_s)


def _pairs(vs: list[_Vehicle], radius_m: float) -> PairScore:
    """The vehicles against each other on the common tick times (a vehicle that ended stays
    where it was, disarmed)."""
    n = max(len(v.t) for v in vs)
    t = next(np.asarray(v.t) for v in vs if len(v.t) == n)
    pos = np.zeros((len(vs), n, 3))
    armed = np.zeros((len(vs), n), bool)
    for k, v in enumerate(vs):
        m = len(v.t)
        if m:
            pos[k, :m], armed[k, :m] = np.asarray(v.pos), np.asarray(v.armed)
            pos[k, m:] = v.pos[-1]
    return score_pairs(t, pos, armed, np.full(len(vs), radius_m))


def fly_solo(world: Scenario, ctl_cfg: ControllerConfig | None = None, opts: SimOptions | None = None,
             fopts: FleetOptions | None = None, tracker_cfg: TrackerConfig | None = None) -> FleetFlight:
    """Each vehicle of the swap alone in the world (the same seed): the reference times."""
    fopts = fopts or FleetOptions()
    flights = [fly_fleet(world, ctl_cfg, opts, fopts, tracker_cfg, only=[i]) for i in range(fopts.vehicles)]
    return FleetFlight([f.vehicles[0] for f in flights], PairScore(0, 0, math.inf, math.inf, {}, 0),
                       {"sent": 0, "lost": 0, "delivered": 0, "bytes": 0}, sum(f.wall_s for f in flights),
                       max(f.sim_s for f in flights))


def fly(world: Scenario, ctl_cfg: ControllerConfig | None = None, opts: SimOptions | None = None,
        fopts: FleetOptions | None = None, tracker_cfg: TrackerConfig | None = None) -> FleetFlight:
    """The fleet, or with fopts.solo each of its vehicles alone."""
    fopts = fopts or FleetOptions()
    return (fly_solo if fopts.solo else fly_fleet)(world, ctl_cfg, opts, fopts, tracker_cfg)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.fleet_sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="scenarios/env1.toml", help="the world (its obstacles, airframe)")
    ap.add_argument("--vehicles", type=int, default=4)
    ap.add_argument("--delay", type=float, default=0.3, help="plans this late, s")
    ap.add_argument("--loss", type=float, default=0.2, help="each copy of a plan lost with this probability")
    ap.add_argument("--non-cooperating", type=int, default=0, help="the last C vehicles publish nothing")
    ap.add_argument("--no-obstacles", action="store_true", help="the swap in free space")
    ap.add_argument("--solo", action="store_true", help="each vehicle alone (the reference times)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a controller key (risk.delta=0.01) or a fleet one (fleet.circle_radius_m=20, "
                         "fleet.config.neighbours.timeout_s=0.5)")
    ap.add_argument("--json", action="store_true", help="one JSON object per flight")
    return ap


def main(argv: list[str] | None = None) -> int:
    from tools.sim import controller_from_overrides

    a = build_parser().parse_args(argv)
    try:
        world = load_scenario(a.scenario)
        from smpc_offboard.contracts.tomlconf import parse_override

        pairs = [parse_override(kv) for kv in a.set]
        fleet = {k.removeprefix("fleet."): v for k, v in pairs if k.startswith("fleet.")}
        fopts = with_overrides(FleetOptions(vehicles=a.vehicles, delay_s=a.delay, loss=a.loss,
                                            non_cooperating=a.non_cooperating, solo=a.solo,
                                            obstacles=not a.no_obstacles), fleet, "--set fleet")
        base = controller_from_overrides([kv for kv in a.set if not kv.strip().startswith("fleet.")])
    except ConfigError as e:
        print(f"tools.fleet_sim: {e}", file=sys.stderr)
        return 2
    for seed in range(a.seed, a.seed + a.seeds):
        s = fly(world, base, SimOptions(seed=seed, seconds=a.seconds), fopts).summary()
        s.pop("per_vehicle")
        out = {"scenario": world.name, "seed": seed, "vehicles": a.vehicles, "delay_s": a.delay, "loss": a.loss, **s}
        print(json.dumps(out) if a.json else "  ".join(f"{k} {v}" for k, v in out.items()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
