"""The daemon's configuration: one TOML file of frozen dataclasses, unknown keys rejected.

`smpc-offboard run --config FILE` with CLI overrides; `smpc-offboard config`
prints every key. See `config/example.toml` for an annotated example.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from smpc_offboard.contracts.geodesy import check_lla
from smpc_offboard.contracts.scenario import EnvironmentSpec, MissionSpec, Scenario, VehicleSpec, load_scenario
from smpc_offboard.contracts.tomlconf import (
    ConfigError,
    describe,
    load_section,
    read_toml,
    set_dotted,
    spec,
    with_overrides,
)
from smpc_offboard.contracts.wire import Plausibility
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.fleet.plans import NeighbourConfig
from smpc_offboard.core.model import QuadParams
from smpc_offboard.core.tracking.sources import SourcesConfig
from smpc_offboard.core.tracking.tracker import TrackerConfig
from smpc_offboard.io.mavlink.config import LinkConfig
from smpc_offboard.io.ros2.config import Ros2Config


@dataclass(frozen=True)
class LoopConfig:
    rate_hz: float = spec(50.0, ge=5.0, le=200.0, doc="control tick")
    stale_state_s: float = spec(0.3, gt=0.0, doc="vehicle state older than this is not used")
    stale_hover_s: float = spec(0.5, ge=0.0, doc="level hover setpoint this long when state goes stale")
    publish_hz: float = spec(10.0, gt=0.0, le=200.0, doc="state/plan/tracks on zenoh")
    log_every: int = spec(1, ge=1, doc="log every Nth tick")
    stats_every_s: float = spec(60.0, ge=0.0, doc="a loop_stats event (tick times, overruns, RSS) this often; 0: off")
    tick_priority: bool = spec(True, doc="the feed, the log and the publisher wait while a tick runs (gate.py)")
    gil_switch_interval_ms: float = spec(
        1.0, gt=0.0, le=50.0,
        doc="Python's thread switch interval: how long another thread may hold the interpreter before "
            "the control loop gets it back (sys.setswitchinterval; CPython's default is 5 ms)")
    realtime: Literal["auto", "off", "required", "nice"] = spec(
        "auto", doc="real-time scheduling of the control loop's thread (realtime.py): auto takes it when "
                    "permitted (root, CAP_SYS_NICE or an rtprio limit), else lowers its nice, and warns when it "
                    "got less than real time; required: refuse to fly without it; nice: only lower its nice "
                    "(fallback_nice); off: leave the thread as it is")
    realtime_policy: Literal["fifo", "rr"] = spec("fifo", doc="SCHED_FIFO or SCHED_RR")
    realtime_priority: int = spec(
        10, ge=1, le=98, doc="its real-time priority: above every normal thread, below the kernel's interrupt "
                             "threads (50) and a PX4 on the same computer; lowered to RLIMIT_RTPRIO if that is less")
    fallback_nice: int = spec(
        -10, ge=-20, le=0, doc="its nice when real time is refused (as far as RLIMIT_NICE permits)")
    cpus: tuple[int, ...] = spec((), ge=0, doc="pin the loop's thread to these CPUs (empty: where the system runs it)")
    others_nice: int = spec(
        0, ge=-20, le=0, doc="the daemon's other threads to this nice when the loop starts (0: leave them; "
                             "not with realtime = off), so that one holding the interpreter when a tick is due "
                             "gets the CPU back sooner")


@dataclass(frozen=True)
class FlightConfig:
    arm: bool = spec(True, doc="false: as --no-arm, a pilot arms and switches")
    shadow: bool = spec(False, doc="compute, log and publish; send nothing")
    idle_thrust: float = spec(0.05, ge=0.0, le=0.3, doc="proof-of-life thrust on the ground")
    proof_of_life_s: float = spec(1.5, ge=1.0, doc="stream before asking for OFFBOARD")
    mode_confirm_s: float = spec(2.0, gt=0.0, doc="wait for the HEARTBEAT to show the mode")
    mode_retries: int = spec(3, ge=1)
    ramp_s: float = spec(1.0, ge=0.0, doc="thrust ramp from idle to the SMPC after arming")
    hold_at_goal_s: float = spec(2.0, ge=0.0)
    land: bool = spec(True, doc="AUTO.LAND after the hold, then wait for disarm")
    disarm_timeout_s: float = spec(60.0, gt=0.0)
    local_origin_enu_m: tuple[float, float, float] | None = spec(
        None, doc="the vehicle's local NED origin in the world (ENU, m); used when no GPS placement "
                  "(--local-origin)")
    world_origin_lla: tuple[float, float, float] | None = spec(
        None, doc="geodetic anchor of the world [lat deg, lon deg, alt m] (default: the scenario's)")
    placement_wait_s: float = spec(3.0, gt=0.0, doc="wait this long for GPS_GLOBAL_ORIGIN / HOME_POSITION")
    heights: Literal["home", "anchor"] = spec(
        "home", doc="home: the world's heights are above the vehicle's home (HOME_POSITION; the EKF origin without "
                    "one), so a mission at 10 m flies 10 m above where it took off whatever the anchor's altitude; "
                    "anchor: above the anchor's altitude (world_origin_lla), as GPS says")
    require_obstacle_feed: bool = spec(True, doc="pre-arm: wait for a first valid detection")
    obstacle_feed_wait_s: float = spec(15.0, gt=0.0)
    feed_timeout_s: float = spec(1.0, gt=0.0, doc="obstacle feed silent this long: slow down and stop")
    feed_stop_s: float = spec(1.5, gt=0.0, doc="time to bring the mission speed to zero")
    max_state_age_preflight_s: float = spec(0.5, gt=0.0)
    min_battery_percent: int = spec(20, ge=0, le=100)
    blocked_hold_s: float = spec(
        20.0, gt=0.0, doc="the guide finds no way through (or the goal covered) this long: Hold, and exit 4")
    no_progress_timeout_s: float = spec(
        30.0, gt=0.0, doc="flying with no progress along the mission this long: Hold, and exit 4")

    def __post_init__(self) -> None:
        if self.world_origin_lla is not None:
            try:
                check_lla(self.world_origin_lla, "flight.world_origin_lla")
            except ValueError as e:
                raise ConfigError([("flight.world_origin_lla", str(e))]) from None


@dataclass(frozen=True)
class ZenohConfig:
    config_file: str = spec("", doc="zenoh JSON5 config; empty: loopback peer listening on `listen`")
    listen: str = spec("tcp/127.0.0.1:7447")
    prefix: str = spec("smpc", nonempty=True)
    vehicle_id: str = spec("", doc="default: the vehicle's MAVLink system id")
    enabled: bool = spec(True)

    def __post_init__(self) -> None:
        v = self.vehicle_id
        if len(v) > 64 or any(c in v for c in "/*$# "):   # a key expression's chunk, and the plan's id (wire)
            raise ConfigError([("vehicle_id", f"{v[:70]!r}: at most 64 characters, none of / * $ # or space")])


@dataclass(frozen=True)
class FleetConfig:
    """Several vehicles, one daemon each (docs/fleet.md): each publishes its plan with its
    uncertainty (smpc.vehicle.plan/2 on <prefix>/vehicles/<vid>/plan) and keeps clear of the
    others' in the same chance constraints and risk budget as obstacles."""

    enabled: bool = spec(True, doc="publish this vehicle's plan and take the other vehicles' (needs zenoh)")
    vehicle_radius_m: float = spec(0.5, gt=0.0, le=10.0, doc="this vehicle's radius: what the others keep clear of")
    priority: int = spec(0, ge=0, le=1000, doc="published with the plan (higher: others give way first; "
                                               "docs/fleet.md)")
    placement_sigma_m: float = spec(
        0.3, ge=0.0, le=50.0,
        doc="1-sigma horizontal error of this vehicle's place in the world (plain GPS 1-2 m, RTK 0.02-0.05 m, "
            "one SITL world 0): in the covariance it publishes, so placement errors count for both vehicles")
    plan_hz: float = spec(10.0, ge=10.0, le=200.0, doc="the plan is published this often while the SMPC solves")
    tracking_floor_m2: float = spec(0.01, gt=0.0, le=100.0,
                                    doc="least variance (m^2) of the published covariance at every stage")
    tracking_horizon_s: float = spec(1.0, gt=0.0, le=10.0,
                                     doc="the published covariance is the tracking error measured up to this far "
                                         "ahead (core.fleet.tracking_error: beyond, the plan's revisions dominate)")
    revision_growth_m2_s: float = spec(1.0, ge=0.0, le=100.0,
                                       doc="variance added per second of a stage past tracking_horizon_s: the "
                                           "allowance for the plan's revisions (they reach the others in the next "
                                           "plan)")
    max_variance_m2: float = spec(25.0, gt=0.0, le=100.0,
                                  doc="the published covariance's largest eigenvalue at most (a plan over the "
                                      "wire's 100 m^2 would be refused: the vehicle would vanish for the others)")
    neighbours: NeighbourConfig = spec(NeighbourConfig(), doc="how the other vehicles' plans are taken "
                                                              "(core.fleet.plans)")


@dataclass(frozen=True)
class LogConfig:
    path: str = spec("", doc="MCAP flight log; empty: runs/flight-<time>.mcap")
    level: Literal["debug", "info", "warning", "error"] = spec(
        "info", doc="what the daemon logs for people on stderr (the EVENT lines on stdout are all there)")
    scene_hz: float = spec(10.0, ge=0.0, le=100.0, doc="Foxglove scene in the log (0: JSON channels only)")


@dataclass(frozen=True)
class VizConfig:
    foxglove: str = spec("", doc="HOST:PORT to serve the flight live over Foxglove's WebSocket protocol; empty: off")
    rate_hz: float = spec(15.0, ge=1.0, le=50.0, doc="live scene rate")


@dataclass(frozen=True)
class DaemonConfig:
    scenario: str = spec("", doc="scenario TOML to take the mission and environment box from")
    mission: MissionSpec | None = spec(None, doc="inline mission (instead of a scenario's)")
    link: LinkConfig = spec(LinkConfig())
    loop: LoopConfig = spec(LoopConfig())
    flight: FlightConfig = spec(FlightConfig())
    controller: ControllerConfig = spec(ControllerConfig())
    tracker: TrackerConfig = spec(TrackerConfig())
    sources: SourcesConfig = spec(SourcesConfig(), doc="tracks and detections of one obstacle (sources.py)")
    plausibility: Plausibility = spec(Plausibility(), doc="what a detection may claim (wire.Plausibility)")
    zenoh: ZenohConfig = spec(ZenohConfig())
    log: LogConfig = spec(LogConfig())
    viz: VizConfig = spec(VizConfig())
    ros2: Ros2Config = spec(Ros2Config(), doc="the daemon on a ROS 2 graph through rmw_zenoh (io/ros2, docs/ros2.md)")
    fleet: FleetConfig = spec(FleetConfig(), doc="other vehicles' plans, and ours for them (docs/fleet.md)")

    def __post_init__(self) -> None:
        if not self.scenario and self.mission is None:
            raise ConfigError([("scenario", "give a scenario file or a [mission] table")])
        if self.ros2.enabled:
            _check_ros2(self.ros2, self.zenoh)


def _check_ros2(r: Ros2Config, z: ZenohConfig) -> None:
    """The ROS 2 bridge feeds the obstacle feed, which lives on the native session; and rmw_zenohd
    listens where the native peer would (7447 by default): one of them must move."""
    if not z.enabled:
        raise ConfigError([("ros2.enabled", "needs zenoh.enabled (the bridge feeds the daemon's obstacle feed); "
                                            "set zenoh.listen to a free endpoint instead of turning zenoh off")])
    if not z.config_file and not r.config_file and r.router == z.listen:
        raise ConfigError([("zenoh.listen", f"{z.listen} is ros2.router, where rmw_zenohd listens: give the "
                                            "daemon's native peer another endpoint (e.g. tcp/127.0.0.1:7448)")])


def load_config(path: str | Path | None, overrides: list[tuple[str, Any]] = ()) -> DaemonConfig:  # type: ignore[assignment]
    data: dict[str, Any] = read_toml(path) if path else {}
    for k, v in overrides:
        set_dotted(data, k, v)
    base = Path(path).parent if path else Path.cwd()
    if isinstance(data.get("scenario"), str) and data["scenario"] and not Path(data["scenario"]).is_absolute():
        cand = base / data["scenario"]
        if not Path(data["scenario"]).exists() and cand.exists():
            data["scenario"] = str(cand)
    return load_section(DaemonConfig, data, "", str(path or "<overrides>"))


def resolve_mission(cfg: DaemonConfig) -> tuple[MissionSpec, EnvironmentSpec | None]:
    """The mission (inline, or the scenario's) and the scenario's environment box, if any."""
    if cfg.mission is not None:
        env = load_scenario(cfg.scenario).environment if cfg.scenario else None
        return cfg.mission, env
    sc = load_scenario(cfg.scenario)
    return sc.mission, sc.environment


def world_anchor(cfg: DaemonConfig) -> tuple[float, float, float] | None:
    """The geodetic anchor of the world: the config's, else the scenario's, else none."""
    if cfg.flight.world_origin_lla is not None:
        return cfg.flight.world_origin_lla
    if cfg.scenario:
        return load_scenario(cfg.scenario).scenario.world_origin_lla
    return None


def with_environment(ctl: ControllerConfig, env: EnvironmentSpec | None) -> ControllerConfig:
    """The controller's soft box and floor from a scenario's environment."""
    if env is None:
        return ctl
    return replace(ctl, bounds_min_enu_m=env.bounds_min_enu_m, bounds_max_enu_m=env.bounds_max_enu_m,
                   altitude_floor_m=env.altitude_floor_m)


def quad_params(v: VehicleSpec, mass_scale: float = 1.0) -> QuadParams:
    """The vehicle the controller believes, from a scenario's vehicle."""
    return QuadParams(v.mass_kg * mass_scale, v.inertia_kg_m2, v.arm_length_m, v.rotor_max_thrust_n,
                      v.drag_coefficient, v.yaw_moment_coefficient_m)


def controller_for_scenario(sc: Scenario, overrides: Mapping[str, Any] | None = None, *,
                            base: ControllerConfig | None = None) -> ControllerConfig:
    """In-process flights (simulator, experiments, test benches): the scenario's environment
    box and its vehicle as the believed one (the daemon reads the vehicle's MPC_THR_HOVER
    instead), then any overrides by dotted key ({"risk.mode": "stage"}), validated."""
    ctl = replace(with_environment(base or ControllerConfig(), sc.environment), params=quad_params(sc.vehicle))
    return with_overrides(ctl, overrides, "controller") if overrides else ctl


def controller_with_environment(cfg: DaemonConfig, env: EnvironmentSpec | None) -> ControllerConfig:
    """The daemon's controller: its [controller] table with the scenario's environment."""
    return with_environment(cfg.controller, env)


def help_text() -> str:
    return "\n".join(describe(DaemonConfig))
