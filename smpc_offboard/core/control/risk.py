"""Risk allocation: how much violation probability each obstacle's rows may take, and the ledger.

Three allocations behind one interface, `deltas(geometry, progress_s) -> delta per obstacle`:
- `StageRisk` (the paper's): the same delta for every row;
- `ObstacleRisk`: a budget per obstacle passed, spread over the boundary steps of its
  encounter (Boole: the probability of any collision step is at most their sum);
- `FlightRisk`: a budget of expected collision steps for the whole flight, spread evenly over
  the boundary steps of the obstacles met and still to pass, lowered by what the ledger says
  the flight has spent, and floored where a smaller share would close a gap between two
  obstacles (then the gap sets the risk, and the ledger shows it).
A budget share p per step becomes the row's delta through the obstacle's spread along its
normal (chance.row_delta_for_collision_risk), capped by risk.delta.

`RiskLedger` is the flight's account: each step, the collision probability of the plan's
next stage summed over the obstacles considered (the expected collision steps, counted at
the MPC step as the scorer counts them), and each obstacle's encounter in boundary steps.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.core import chance
from smpc_offboard.core.control import rows_kernel
from smpc_offboard.core.control.config import RiskConfig
from smpc_offboard.core.control.rows import RowGeometry
from smpc_offboard.core.missions import Mission

F64 = NDArray[np.float64]
MET_MAX = 256  # obstacles kept by id in the flight's account of encounters; beyond, folded into sums


@dataclass
class Encounter:
    flown: float = 0.0   # boundary steps flown (MPC steps, 10 Hz)
    total: float = 0.0   # boundary steps of the encounter: flown + planned, never decreasing


@dataclass
class RiskLedger:
    """The expected collision steps spent so far, and the encounters of the obstacles considered."""

    initial_boundary_steps: float = 0.0     # an encounter's assumed length before a plan shows it
    spent: float = 0.0
    encounters: dict[str, Encounter] = field(default_factory=dict)

    def record(self, ids: tuple[str, ...], boundary: NDArray[np.bool_], margin_next_m: F64, sigma_next_m: F64,
               steps: float) -> None:
        """One control tick of `steps` MPC steps: the plan's boundary steps per obstacle
        (boundary (K, N)), and the collision probability of its next stage, whose distance
        beyond each obstacle's radius along the normal is margin_next_m (K,)."""
        self.spent += float(chance.collision_probability(margin_next_m, sigma_next_m).sum()) * steps
        out: dict[str, Encounter] = {}
        on_now, n_planned = boundary[:, 0].tolist(), np.count_nonzero(boundary, axis=1).tolist()
        for oid, on, n in zip(ids, on_now, n_planned, strict=True):
            e = self.encounters.get(oid, Encounter(0.0, self.initial_boundary_steps))
            flown = e.flown + (steps if on else 0.0)
            out[oid] = Encounter(flown, max(e.total, flown + float(n)))
        self.encounters = out  # the obstacles considered now; the others are forgotten

    def total_of(self, oid: str) -> float:
        e = self.encounters.get(oid)
        return self.initial_boundary_steps if e is None else e.total


class RiskAllocator(Protocol):
    step_risk: float  # the collision probability allocated per boundary step at the last step (0: none)

    def deltas(self, geo: RowGeometry, progress_s: float) -> F64: ...


class StageRisk:
    """The paper's: delta for every row."""

    def __init__(self, cfg: RiskConfig) -> None:
        self.delta, self.step_risk = cfg.delta, 0.0

    def deltas(self, geo: RowGeometry, progress_s: float) -> F64:
        return np.full(len(geo.ids), self.delta)


class ObstacleRisk:
    """per_obstacle for each obstacle passed, over the boundary steps of its encounter."""

    def __init__(self, cfg: RiskConfig, r_safe_m: float, ledger: RiskLedger) -> None:
        self.cfg, self.r_safe_m, self.ledger, self.step_risk = cfg, r_safe_m, ledger, 0.0

    def deltas(self, geo: RowGeometry, progress_s: float) -> F64:
        n_b = np.array([self.ledger.total_of(oid) for oid in geo.ids])
        d = chance.row_delta_for_collision_risk(self.cfg.per_obstacle / np.maximum(n_b, 1.0), geo.sigma_obstacle,
                                                self.r_safe_m)
        return np.minimum(d, self.cfg.delta)


class FlightRisk:
    """per_flight expected collision steps for the whole flight (see the module's doc)."""

    def __init__(self, cfg: RiskConfig, r_safe_m: float, mpc_dt_s: float, mission: Mission,
                 ledger: RiskLedger) -> None:
        self.cfg, self.r_safe_m, self.ledger = cfg, r_safe_m, ledger
        self.encounter_steps = cfg.flight_encounter_s / mpc_dt_s
        self.path_xy, self.path_t = mission.points[::4, :2].copy(), mission.times[::4].tolist()  # ~1 m apart
        self.step_risk = 0.0
        self.met: dict[str, float] = {}    # id -> the boundary steps of its encounter (kept)
        self.flown: dict[str, float] = {}  # id -> of them, flown
        self.met_folded = self.flown_folded = 0.0

    def ahead(self, progress_s: float, means_xy: F64, radii: F64) -> NDArray[np.bool_]:
        """The obstacles whose edge is within corridor_m of the rest of the path: still to pass."""
        pts = self.path_xy[bisect.bisect_left(self.path_t, progress_s - 1e-9):]
        if len(pts) == 0:
            pts = self.path_xy[-1:]
        return np.asarray(rows_kernel.nearest_distance(means_xy, pts) - radii <= self.cfg.corridor_m + self.r_safe_m)

    def deltas(self, geo: RowGeometry, progress_s: float) -> F64:
        cfg = self.cfg
        ahead = self.ahead(progress_s, geo.means_now, geo.radii_all)
        rest = int(np.count_nonzero(ahead)) - int(np.count_nonzero(ahead[geo.selected]))  # to pass, not in the QP
        self._account(geo.ids, ahead[geo.selected])
        steps = self.met_folded + sum(self.met.values()) + rest * self.encounter_steps
        budget = (1.0 - cfg.reserve) * cfg.per_flight   # what the plan may spend by its own ledger
        even = budget / max(steps, 1.0)
        # the ledger's feedback: a flight that has spent more than its share so far spreads
        # what is left over the steps to come; never above the even share, never below a tenth
        to_come = max(steps - self.flown_folded - sum(self.flown.values()), self.encounter_steps)
        self.step_risk = min(even, max((budget - self.ledger.spent) / to_come, 0.1 * even))
        d = np.minimum(chance.row_delta_for_collision_risk(np.full(len(geo.ids), self.step_risk),
                                                           geo.sigma_obstacle, self.r_safe_m), cfg.delta)
        if cfg.gap_width_m > 0.0 and len(geo.radii_all) > 1:
            d = np.maximum(d, np.minimum(self.gap_floor(geo), min(cfg.delta, cfg.gap_delta_max)))
        return d

    def gap_floor(self, geo: RowGeometry) -> F64:
        """Each obstacle's delta raised so that its back-off is at most half of what its nearest
        neighbour leaves (less 2 r_safe and gap_width_m): a smaller share would close the gap,
        and the plan, held only by the QP's slack, is pulled through it (environment 2)."""
        room = rows_kernel.gap_room(geo.means_now, geo.radii_all, geo.selected, self.r_safe_m, self.cfg.gap_width_m)
        return np.where(room > 0.0, chance.row_delta_for_back_off(room, geo.sigma_obstacle), 0.0)

    def _account(self, ids: tuple[str, ...], ahead: NDArray[np.bool_]) -> None:
        """The flight's boundary steps: of each obstacle met, its encounter (never decreasing);
        of one still ahead, at least flight_encounter_s."""
        for i, oid in enumerate(ids):
            e = self.ledger.encounters.get(oid)
            total, flown = (e.total, e.flown) if e is not None else (0.0, 0.0)
            self.met[oid] = max(self.met.get(oid, 0.0), total, self.encounter_steps if ahead[i] else 0.0)
            self.flown[oid] = max(self.flown.get(oid, 0.0), flown)
        if len(self.met) > MET_MAX:  # a flood of ids: the ones not considered now are folded into sums
            now = set(ids)
            for oid in [o for o in self.met if o not in now]:
                self.met_folded += self.met.pop(oid)
                self.flown_folded += self.flown.pop(oid, 0.0)


def make_allocator(cfg: RiskConfig, r_safe_m: float, mpc_dt_s: float, mission: Mission,
                   ledger: RiskLedger) -> RiskAllocator:
    if cfg.mode == "stage":
        return StageRisk(cfg)
    if cfg.mode == "obstacle":
        return ObstacleRisk(cfg, r_safe_m, ledger)
    return FlightRisk(cfg, r_safe_m, mpc_dt_s, mission, ledger)
