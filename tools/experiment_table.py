"""The experiments as data: for each, its worlds and its variants of today's defaults.

A variant is a short name and the dotted keys it changes from today's defaults
(`controller.risk.mode`, `tracker.model`, `sim.predictions`: the tables of ControllerConfig,
TrackerConfig and tools.sim.SimOptions); `extra` names the swept values it stands for (the
table's columns, `--where`, the charts). A world is a scenario file (with an optional edit,
tools.worlds.EDITS) or a range of generated worlds (tools.worlds). `tools.experiments`
resolves each world x variant into a complete configuration and keys its results by a hash
of that: change a default, a variant or a world, and what it changes is flown again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

Pairs = tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: Pairs = ()
    extra: Pairs = ()


@dataclass(frozen=True)
class FromFile:
    label: str                 # the table's `env` column
    path: str                  # relative to the repository
    edit: str = ""             # a tools.worlds.EDITS name


@dataclass(frozen=True)
class Generated:
    """Worlds first_seed .. first_seed + count - 1 of tools.worlds (count: `--worlds`)."""

    count: int = 200
    knobs: Pairs = ()
    first_seed: int = 1


@dataclass(frozen=True)
class Plan:
    about: str
    worlds: tuple[FromFile | Generated, ...]
    variants: tuple[Variant, ...]
    seeds: int = 100
    rows: tuple[str, ...] | None = None     # pool the settings that share these label keys (None: a row each)
    paper: Pairs = ()                        # variant name -> the paper's figure
    detail: bool = False                     # the report by cause, the missed goals, the path's cusps
    fleet: bool = False                      # fleets (tools.fleet_sim; `fleet.KEY` overrides FleetOptions)


def v(name: str, overrides: dict[str, Any] | None = None, **extra: Any) -> Variant:
    return Variant(name, tuple((overrides or {}).items()), tuple(extra.items()))


def stage(delta: float) -> dict[str, Any]:
    """The paper's risk: delta for every row."""
    return {"controller.risk.mode": "stage", "controller.risk.delta": delta}


def fixed(c: float) -> dict[str, Any]:
    """The paper's sweeps: one fixed covariance for every obstacle."""
    return {"controller.obstacles.covariance_source": "fixed",
            "controller.obstacles.fixed_covariance_m2": ((c, 0.0), (0.0, c))}


ENV1 = FromFile("env1", "scenarios/env1.toml")
ENV2 = FromFile("env2", "scenarios/env2.toml")
SHORT = FromFile("short", "scenarios/short.toml")
CROSSING = FromFile("env1 crossing", "scenarios/env1.toml", "crossing")
DEFAULT = v("default")
# the default before issue 27: no guide path, the static tracker, no slowing near obstacles, the gap
# floor up to the per-row cap (issue 28's redesign is checked against its figures with this)
BEFORE_27 = {"controller.guide.enabled": False, "tracker.model": "static", "controller.reference.slow_within_s": 0.0,
             "controller.risk.gap_delta_max": 0.05}
DELTAS = (0.35, 0.25, 0.15, 0.05, 0.01)
# CI's generated worlds: short missions, few obstacles (a flight of about 10-20 simulated s)
SMOKE_KNOBS: Pairs = (("legs", (1, 2)), ("leg_length_m", (6.0, 8.0)), ("obstacles", (4, 5)))



def fleet(n: int, delay_s: float = 0.3, loss: float = 0.2, non_cooperating: int = 0, obstacles: bool = True,
          solo: bool = False, **more: Any) -> dict[str, Any]:
    """A fleet variant: the antipodal swap of n vehicles (tools.fleet_sim.FleetOptions)."""
    return {"fleet.vehicles": n, "fleet.delay_s": delay_s, "fleet.loss": loss, "fleet.non_cooperating": non_cooperating,
            "fleet.obstacles": obstacles, "fleet.solo": solo, **{f"fleet.{k}": val for k, val in more.items()}}


# the slowing near other vehicles off (its floor as it was then: the configuration of the flights
# from before it was on, whose results are kept); alone, a vehicle has no neighbour to slow for,
# so the solo flights are the same with it off
NO_VEHICLE_SLOWING = {"controller.reference.vehicle_slow_within_s": 0.0, "controller.reference.vehicle_slow_floor": 0.5}


def solo(n: int, obstacles: bool = True, **more: Any) -> Variant:
    """Each of the n vehicles alone in the world (the reference times)."""
    return v(f"{n} solo", {**fleet(n, 0.0, 0.0, obstacles=obstacles, solo=True, **more), **NO_VEHICLE_SLOWING})


def swap_variants(ns: tuple[int, ...], obstacles: bool, without: tuple[int, ...] = ()) -> tuple[Variant, ...]:
    """n vehicles with plans 300 ms late and 20 % lost, each of them alone (the solo times), and
    for the n in `without` the same without the slowing near other vehicles."""
    return tuple(x for n in ns for x in (
        v(f"{n} vehicles", fleet(n, obstacles=obstacles)), solo(n, obstacles),
        *((v(f"{n} vehicles, no slowing near vehicles", {**fleet(n, obstacles=obstacles), **NO_VEHICLE_SLOWING}),)
          if n in without else ())))


PLANS: dict[str, Plan] = {
    "smoke": Plan("CI's smoke sweep: the short scenario, the default and the paper's delta 0.15",
                  (SHORT,), (DEFAULT, v("stage 0.15", stage(0.15), delta=0.15)), seeds=2),
    "smoke-worlds": Plan("CI's smoke of the random worlds: three short generated worlds, one seed",
                         (Generated(3, SMOKE_KNOBS),), (DEFAULT,), seeds=1, rows=("variant",), detail=True),
    "random-worlds": Plan(
        "generated worlds (tools.worlds: 1-3 legs of 6-14 m at 2-4 m/s, 4-10 obstacles of 2-6 m of every motion, "
        "waypoints inside obstacles, pairs with gaps, crossing obstacles), never tuned on, at the default",
        (Generated(),), (DEFAULT,), seeds=3, rows=("variant",), detail=True),
    "held-out-worlds": Plan(
        "generated worlds 5001-5200, one seed each, at the default: first flown on 2026-12-21 after the guide's "
        "sweep, where random-worlds' and crossing's failures had been looked at while designing it",
        (Generated(200, first_seed=5001),), (DEFAULT,), seeds=1, rows=("variant",), detail=True),
    "tuning-worlds": Plan(
        "the generated worlds the guide, the gap rule and the slowing were tuned on (1000-1039, 3000-3239; "
        "random-worlds and random-worlds-parts are never looked at while tuning): where a change is tried first", (
            Generated(40, first_seed=1000), Generated(240, first_seed=3000)), (DEFAULT,), seeds=1, rows=("variant",),
        detail=True),
    "random-worlds-parts": Plan(
        "the generated worlds with each part of the default taken away: the guide path, the IMM tracker, and "
        "all of issue 27's (the default before it)", (Generated(60, first_seed=2001),),
        (DEFAULT, v("no guide", {"controller.guide.enabled": False}), v("tracker static", {"tracker.model": "static"}),
         v("before issue 27", BEFORE_27)),
        seeds=1, rows=("variant",), detail=True),
    "environments": Plan(
        "Fig. 5-8: the default and the paper's SMPC (delta 0.05 per stage, the tracker's covariance) against the "
        "deterministic controller (the obstacles' means, no covariance; -scp: converged within each step)",
        (ENV1, ENV2), (DEFAULT, v("smpc", stage(0.05)), v("deterministic", {**stage(0.05), **fixed(0.0)}),
                       v("deterministic-scp", {**stage(0.05), **fixed(0.0),
                                               "controller.obstacles.linearization": "converged"})), seeds=30),
    "covariance-sweep": Plan(
        "Fig. 9-11: true covariance 1, delta 0.15 per stage, the controller's fixed covariance swept", (ENV1,),
        tuple(v(f"covariance {c:g}", {**stage(0.15), **fixed(c)}, covariance=c) for c in (0.0, 0.25, 0.5, 1.0, 2.0,
                                                                                         4.0)),
        seeds=20, paper=(("covariance 0", "~19 collisions"), ("covariance 2", "2"),
                         ("covariance 4", "goal not reached"))),
    "tolerance-sweep": Plan(
        "Fig. 12-14: delta per stage swept, the tracker's covariance", (ENV1,),
        tuple(v(f"stage {d:g}", stage(d), delta=d) for d in DELTAS), seeds=30,
        paper=(("stage 0.35", "14"), ("stage 0.25", "6"), ("stage 0.05", "1"))),
    "tolerance-sweep-fixed": Plan(
        "Fig. 12-14: delta per stage swept, the paper's fixed covariance 1", (ENV1,),
        tuple(v(f"stage {d:g}", {**stage(d), **fixed(1.0)}, delta=d) for d in DELTAS), seeds=20,
        paper=(("stage 0.35", "14"), ("stage 0.25", "6"), ("stage 0.05", "1"))),
    "chance-validity": Plan(
        "how often the true obstacle violates an active (tight) half-space, against delta; the true covariance "
        "given, and the tracker's", (ENV1,),
        tuple(v(f"stage {d:g} {p}", {**stage(d), "sim.predictions": p}, delta=d, predictions=p)
              for p in ("truth", "tracker") for d in (0.35, 0.15, 0.05)), seeds=100),
    "linearization": Plan(
        "the half-spaces' point: the current position (the paper's) against the previous plan shifted", (ENV1,),
        tuple(v(f"stage {d:g} {lin}", {**stage(d), "controller.obstacles.linearization": lin}, delta=d,
                linearization=lin) for d in (0.35, 0.15, 0.05) for lin in ("current", "plan")), seeds=20),
    "tracker-covariance": Plan(
        "what the controller is told: the true means and covariances, the tracker's, or the last noisy detection "
        "as the mean (the default and delta 0.05 per stage)", (ENV1,),
        tuple(v(f"{base} {p}", {**over, "sim.predictions": p}, predictions=p)
              for base, over in (("default", {}), ("stage 0.05", stage(0.05)))
              for p in ("truth", "tracker", "detections")), seeds=20),
    "crossing": Plan(
        "obstacles on constant-velocity paths timed to cross the drone's (0.6 and 1 m/s): the default, and the "
        "tracker's models", (CROSSING,),
        (DEFAULT, v("tracker auto", {"tracker.model": "auto"}),
         v("tracker constant_velocity", {"tracker.model": "constant_velocity"}),
         v("obstacle 0.01, tracker auto", {"controller.risk.mode": "obstacle", "tracker.model": "auto"})), seeds=300),
    "risk-time": Plan(
        "uniform per-stage deltas against budgets per obstacle and per flight, environment 1 (the risk-time chart)",
        (ENV1,),
        tuple(v(f"stage {d:g}", stage(d), risk="stage", value=d) for d in (0.15, 0.05, 0.01, 0.003, 0.001, 0.0003))
        + tuple(v(f"obstacle {b:g}", {"controller.risk.mode": "obstacle", "controller.risk.per_obstacle": b},
                  risk="obstacle", value=b) for b in (1.0, 0.1, 0.01, 0.001))
        + tuple(v(f"flight {b:g}", {"controller.risk.per_flight": b}, risk="flight", value=b)
                for b in (1.0, 0.1, 0.01, 0.001)), seeds=20),
    "risk-headline": Plan(
        "the default (the flight budget 0.01 with its gap floor and the cross-track clamp) against delta 0.05 per "
        "stage, the per-obstacle budget and the default without each of its parts, many seeds", (ENV1, ENV2),
        (v("default", risk="flight", value=0.01), v("stage 0.05", stage(0.05), risk="stage", value=0.05),
         v("obstacle 0.01", {"controller.risk.mode": "obstacle"}, risk="obstacle", value=0.01),
         v("no reserve", {"controller.risk.reserve": 0.0}, risk="flight", value=0.01),
         v("recovery 2", {"controller.obstacles.recovery_acc_m_s2": 2.0}, risk="flight", value=0.01),
         v("no gap floor", {"controller.risk.gap_width_m": 0.0}, risk="flight", value=0.01),
         v("no cross-track clamp", {"controller.reference.cross_track_max_m": 0.0}, risk="flight", value=0.01),
         v("before issue 27", BEFORE_27, risk="flight", value=0.01)),
        seeds=300),
    "fleet-smoke": Plan("CI's smoke of the fleet: two vehicles head on in free space (circle 8 m), and each alone",
                        (ENV1,), (v("2 vehicles", fleet(2, obstacles=False, circle_radius_m=8.0)),
                                  solo(2, False, circle_radius_m=8.0)),
                        seeds=1, fleet=True),
    "fleet-swap": Plan("the antipodal swap in free space (circle 32 m, one height), plans 300 ms late and 20 % lost: "
                       "2, 4, 8 and 16 vehicles, and each alone", (ENV1,), swap_variants((2, 4, 8, 16), False),
                       seeds=30, fleet=True),
    "fleet-env1": Plan("the antipodal swap through environment 1's obstacles (circle 32 m about its middle one), "
                       "plans 300 ms late and 20 % lost: 4 and 8 vehicles, and each alone", (ENV1,),
                       swap_variants((4, 8), True, without=(4, 8)), seeds=100, fleet=True),
    "fleet-network": Plan("4 vehicles through environment 1, the plans' delay (0, 100, 300 ms) and loss (0, 20, 50 %)",
                          (ENV1,), tuple(v(f"4, {1000 * d:g} ms, {100 * p:g} %", fleet(4, d, p))
                                         for d in (0.0, 0.1, 0.3) for p in (0.0, 0.2, 0.5))
                          + (solo(4),),
                          seeds=10, fleet=True),
    "fleet-noncooperating": Plan(
        "4 vehicles through environment 1, the last one publishing no plan and taking none (the others see it only "
        "through the detector, as a moving obstacle)", (ENV1,),
        (v("4 vehicles", fleet(4)), v("4, 1 not cooperating", fleet(4, non_cooperating=1)),
         solo(4)), seeds=30, fleet=True),
    "model": Plan("the attitude prediction model against the full (12-state) one", (ENV1,),
                  (DEFAULT, v("full model", {"controller.model": "full"})), seeds=30),
}
