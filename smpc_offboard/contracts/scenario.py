"""The scenario file: one TOML describing a world (design.md, "Scenario files").

Every program reads scenarios through `load_scenario`, which rejects unknown keys and names
every bad key, type or range. Positions are world ENU, metres; SI units throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from smpc_offboard.contracts.tomlconf import ConfigError, load_section, read_toml, spec

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Mat2 = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class ScenarioInfo:
    name: str = spec(doc="scenario name", nonempty=True)
    description: str = spec("", doc="free text")
    world_origin_lla: Vec3 | None = spec(
        None, doc="geodetic anchor of the world frame [lat deg, lon deg, alt m]: ENU at this point")

    def __post_init__(self) -> None:
        w = self.world_origin_lla
        if w is not None and not (-90.0 <= w[0] <= 90.0 and -180.0 <= w[1] <= 180.0 and -1e3 <= w[2] <= 1e5):
            raise ConfigError([("scenario.world_origin_lla", f"{list(w)} is not [lat deg, lon deg, alt m]")])


@dataclass(frozen=True)
class VehicleSpec:
    """The TRUE vehicle (the mock's plant). The daemon has its own model config."""

    start_enu_m: Vec3 = spec(doc="start position on the ground, world ENU")
    start_yaw_enu_rad: float = spec(0.0, doc="start heading, ENU (0 = east)")
    mass_kg: float = spec(1.5, gt=0.0)
    inertia_kg_m2: Vec3 = spec((0.029, 0.029, 0.055), gt=0.0, doc="diagonal Ixx, Iyy, Izz")
    arm_length_m: float = spec(0.23, gt=0.0)
    rotor_max_thrust_n: float = spec(7.0, gt=0.0, doc="per rotor")
    rotor_min_thrust_n: float = spec(0.0, ge=0.0, doc="per rotor, when armed")
    motor_time_constant_s: float = spec(0.02, gt=0.0)
    drag_coefficient: float = spec(0.1, ge=0.0, doc="linear drag, N per m/s")
    yaw_moment_coefficient_m: float = spec(0.016, gt=0.0, doc="rotor drag moment / thrust")
    rotor_layout: Literal["x", "plus"] = spec("x", doc="x (PX4 quad x) or plus (the paper's)")
    thrust_model_factor: float = spec(
        0.0, ge=0.0, le=1.0, doc="PX4 THR_MDL_FAC: 0 linear, 1 quadratic command-to-thrust"
    )

    def __post_init__(self) -> None:
        hover = self.mass_kg * 9.80665 / (4 * self.rotor_max_thrust_n)
        if hover >= 0.9:
            raise ConfigError([("rotor_max_thrust_n", f"cannot hover: needs {hover:.0%} thrust")])
        if self.rotor_min_thrust_n >= self.rotor_max_thrust_n:
            raise ConfigError([("rotor_min_thrust_n", "must be below rotor_max_thrust_n")])


@dataclass(frozen=True)
class MissionSpec:
    kind: Literal["line", "polynomial", "helix", "waypoints"] = spec(doc="reference path kind")
    waypoints_enu_m: tuple[Vec3, ...] = spec((), doc="line: 2 points; waypoints: >= 2")
    speed_m_s: float = spec(3.0, gt=0.0, le=20.0, doc="cruise speed along the path")
    takeoff_speed_m_s: float = spec(1.5, gt=0.0, le=5.0, doc="climb speed of the take-off")
    goal_tolerance_m: float = spec(1.0, gt=0.0)
    poly_x: tuple[float, ...] = spec((), doc="polynomial: x(s), s in [0,1], ascending powers")
    poly_y: tuple[float, ...] = spec((), doc="polynomial: y(s)")
    poly_z: tuple[float, ...] = spec((), doc="polynomial: z(s)")
    helix_center_enu_m: Vec3 = spec((0.0, 0.0, 10.0), doc="helix: centre at its start height")
    helix_radius_m: float = spec(10.0, gt=0.0)
    helix_climb_per_turn_m: float = spec(2.0)
    helix_turns: float = spec(1.0, gt=0.0)
    helix_start_angle_rad: float = spec(0.0)

    def __post_init__(self) -> None:
        probs: list[tuple[str, str]] = []
        n = len(self.waypoints_enu_m)
        if self.kind == "line" and n != 2:
            probs.append(("waypoints_enu_m", f"a line needs exactly 2 points, got {n}"))
        if self.kind == "waypoints" and n < 2:
            probs.append(("waypoints_enu_m", f"needs at least 2 points, got {n}"))
        if self.kind == "polynomial":
            for k in ("poly_x", "poly_y", "poly_z"):
                if not getattr(self, k):
                    probs.append((k, "required for a polynomial mission"))
        if self.kind in ("line", "waypoints"):
            pts = np.asarray(self.waypoints_enu_m, dtype=float).reshape(-1, 3)
            if n >= 2 and np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) < 1e-6):
                probs.append(("waypoints_enu_m", "consecutive points must differ"))
        if probs:
            raise ConfigError(probs)


@dataclass(frozen=True)
class ObstacleSpec:
    id: str = spec(doc="unique id, used in Zenoh keys", nonempty=True)
    center_enu_m: Vec2 = spec(doc="mean (gaussian) or start position")
    radius_m: float = spec(gt=0.0)
    motion: Literal["gaussian", "random_walk", "constant_velocity", "static"] = spec("gaussian")
    covariance_m2: Mat2 = spec(((1.0, 0.0), (0.0, 1.0)), doc="gaussian: spread of the redraw")
    redraw_hz: float = spec(10.0, gt=0.0, le=1000.0, doc="gaussian: redraw rate")
    velocity_enu_m_s: Vec2 = spec((0.0, 0.0), doc="constant_velocity: initial velocity")
    accel_noise_m_s2: float = spec(0.3, ge=0.0, doc="constant_velocity: white-noise accel std")
    max_speed_m_s: float = spec(2.0, gt=0.0, doc="constant_velocity / random_walk speed bound")
    diffusion_m2_s: float = spec(0.5, ge=0.0, doc="random_walk: position variance growth")
    max_offset_m: float = spec(10.0, gt=0.0, doc="random_walk: stays within this of centre")

    def __post_init__(self) -> None:
        c = np.asarray(self.covariance_m2, dtype=float)
        if not np.allclose(c, c.T, atol=1e-12) or np.min(np.linalg.eigvalsh(c)) < -1e-12:
            raise ConfigError([("covariance_m2", "must be symmetric positive semi-definite")])


@dataclass(frozen=True)
class DetectorSpec:
    rate_hz: float = spec(20.0, gt=0.0, le=1000.0)
    noise_m: float = spec(0.2, ge=0.0, doc="std of the position measurement noise")
    dropout: float = spec(0.0, ge=0.0, lt=1.0, doc="probability a detection is lost")
    delay_s: float = spec(0.0, ge=0.0, le=5.0, doc="latency of each detection")


@dataclass(frozen=True)
class WindSpec:
    enabled: bool = spec(False, doc="Dryden gusts on the mock's plant")
    mean_enu_m_s: Vec3 = spec((0.0, 0.0, 0.0))
    sigma_m_s: Vec3 = spec((1.0, 1.0, 0.5), ge=0.0, doc="turbulence intensity per axis")
    length_scale_m: Vec3 = spec((200.0, 200.0, 50.0), gt=0.0, doc="Dryden scale lengths")


@dataclass(frozen=True)
class EnvironmentSpec:
    bounds_min_enu_m: Vec3 = spec((-100.0, -100.0, 0.0), doc="environment box (soft in the MPC)")
    bounds_max_enu_m: Vec3 = spec((100.0, 100.0, 40.0))
    altitude_floor_m: float = spec(1.0, ge=0.0, doc="soft floor once airborne")

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.bounds_min_enu_m), np.asarray(self.bounds_max_enu_m)
        if np.any(lo >= hi):
            raise ConfigError([("bounds_max_enu_m", "must exceed bounds_min_enu_m on every axis")])


@dataclass(frozen=True)
class Scenario:
    scenario: ScenarioInfo
    vehicle: VehicleSpec
    mission: MissionSpec
    obstacles: tuple[ObstacleSpec, ...] = spec(())
    detector: DetectorSpec = spec(DetectorSpec())
    wind: WindSpec = spec(WindSpec())
    environment: EnvironmentSpec = spec(EnvironmentSpec())

    def __post_init__(self) -> None:
        ids = [o.id for o in self.obstacles]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError([("obstacles", f"duplicate ids: {', '.join(dup)}")])

    @property
    def name(self) -> str:
        return self.scenario.name


def scenario_from_dict(data: dict[str, Any], source: str = "") -> Scenario:
    return load_section(Scenario, data, "", source)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario TOML file; raise ConfigError naming every bad key."""
    return scenario_from_dict(read_toml(path), str(path))
