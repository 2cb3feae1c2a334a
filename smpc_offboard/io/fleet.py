"""The other vehicles' plans over Zenoh: <prefix>/vehicles/*/plan (smpc.vehicle.plan/2), ours left out.

`PlanFeed` decodes and checks each plan on Zenoh's thread (wire.decode_plan, then
wire.check_plausible: a plan cannot take a flight), keeps the latest of each vehicle under a
lock, and hands the loop's tick a list of them (`plans`); the tick predicts them
(app.fleet). Everything is counted: received, accepted, rejected by cause, out of order,
dropped stale (older than fleet.neighbours.timeout_s at a tick), the neighbours now. A
malformed payload is logged once per cause, never raised.

Time between vehicles. A plan's stamp is its sender's wall clock; its age at a tick is the
receiver's clock less the stamp, which holds the network's delay and the clocks' offset.
The offset is bounded by configuration (fleet.neighbours.clock_offset_bound_s, widening the
prediction by the neighbour's speed times it) and measured: per neighbour the least
receive-minus-stamp seen, d_min = latency_min + offset (receiver's clock less the sender's),
bounds the offset from above. A d_min below -bound proves the sender's clock ahead by more
than the bound; a d_min above the bound says the plans arrive that late or the clocks
differ that much: both are said once per neighbour (`on_event`, as are a vehicle first heard
and one lost). On real vehicles the clocks come from NTP, PTP or the GPS time (docs/fleet.md).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.types import VehiclePlan
from smpc_offboard.core.fleet.plans import NeighbourConfig

log = logging.getLogger(__name__)
MIN_SAMPLES_FOR_WARNING = 20   # receive-minus-stamp samples of a neighbour before its offset is judged


@dataclass
class _Delay:
    """A neighbour's receive-minus-stamp (s): least, last, mean, how many."""

    n: int = 0
    min_s: float = math.inf
    max_s: float = -math.inf
    sum_s: float = 0.0
    told: set[str] = field(default_factory=set)

    def add(self, d: float) -> None:
        self.n += 1
        self.min_s, self.max_s, self.sum_s = min(self.min_s, d), max(self.max_s, d), self.sum_s + d

    def as_dict(self) -> dict[str, Any]:
        return {"n": self.n, "min_ms": round(self.min_s * 1e3, 2), "mean_ms": round(self.sum_s / self.n * 1e3, 2),
                "max_ms": round(self.max_s * 1e3, 2)}


@dataclass
class PlanStats:
    received: int = 0
    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    out_of_order: int = 0       # older than the latest of its vehicle
    own: int = 0                # our own plan, heard back (not a neighbour)
    dropped_stale: int = 0      # older than timeout_s at a tick: removed
    delays: dict[str, _Delay] = field(default_factory=dict)

    def as_dict(self, neighbours: int) -> dict[str, Any]:
        return {"received": self.received, "accepted": self.accepted, "rejected": dict(self.rejected),
                "out_of_order": self.out_of_order, "own": self.own, "dropped_stale": self.dropped_stale,
                "neighbours": neighbours, "delay": {k: v.as_dict() for k, v in self.delays.items() if v.n}}


class PlanFeed:
    """The latest plan of every other vehicle, from Zenoh's thread to the loop's tick."""

    def __init__(self, session: Any, own_id: str, cfg: NeighbourConfig, prefix: str = "smpc",
                 limits: wire.Plausibility | None = None,
                 box: tuple[Sequence[float], Sequence[float]] | None = None,
                 wall_clock: Callable[[], float] | None = None, gate: Any = None,
                 on_event: Callable[[str, dict[str, Any]], None] | None = None) -> None:
        self.session, self.own_id, self.cfg, self.prefix = session, own_id, cfg, prefix
        self.limits, self.box = limits or wire.Plausibility(), box
        self._wall = wall_clock or time.time
        self.gate = gate                    # the control tick's priority (gate.TickGate)
        self.on_event = on_event           # ("heard" | "lost" | "clock_ahead" | "clock_late", fields)
        self.lock = threading.Lock()
        self.latest: dict[str, VehiclePlan] = {}
        self.stats = PlanStats()
        self._logged: set[str] = set()
        self._sub: Any = None
        # a bound on the vehicles remembered: the nearest max_neighbours are predicted, more are kept
        self.max_vehicles = max(4 * cfg.max_neighbours, 16)

    def start(self) -> None:
        self._sub = self.session.declare_subscriber(f"{self.prefix}/vehicles/*/plan", self._on_sample)

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    def _on_sample(self, sample: Any) -> None:
        if self.gate is not None:
            self.gate.wait_idle()
        try:
            payload, key = sample.payload.to_bytes(), str(sample.key_expr)
        except Exception:  # a sample we cannot even read
            self._reject("payload", "unreadable sample")
            return
        self.handle(key, payload)

    def handle(self, key: str, payload: bytes) -> bool:
        """Decode, check and keep one plan by its key (also the tests' entry point)."""
        parts = key.split("/")
        if len(parts) >= 2 and parts[-2] == self.own_id:
            with self.lock:
                self.stats.own += 1
            return False
        with self.lock:
            self.stats.received += 1
        plan = wire.decoded(lambda: wire.decode_plan(payload), self._reject)
        if plan is None:
            return False
        if len(parts) >= 2 and parts[-2] != plan.vehicle_id:
            self._reject("id", f"key {key} does not match id {plan.vehicle_id}")
            return False
        return self._take(plan)

    def take(self, plan: VehiclePlan) -> bool:
        """A decoded plan (the simulator's network hands them so): checked, and kept if it is
        its vehicle's newest."""
        with self.lock:
            if plan.vehicle_id == self.own_id:
                self.stats.own += 1
                return False
            self.stats.received += 1
        return self._take(plan)

    def _take(self, plan: VehiclePlan) -> bool:
        now = self._wall()

        def plausible() -> VehiclePlan:
            wire.check_plausible(plan, self.limits, now, self.box)
            return plan

        if wire.decoded(plausible, self._reject) is None:
            return False
        with self.lock:
            ok, said = self._keep(plan, now)
        if self.on_event is not None:
            for kind, fields in said:
                self.on_event(kind, fields)
        return ok

    def _keep(self, plan: VehiclePlan, now: float) -> tuple[bool, list[tuple[str, dict[str, Any]]]]:
        """(under the lock) The newest of each vehicle; its delay measured; what to say."""
        vid, st = plan.vehicle_id, self.stats
        old = self.latest.get(vid)
        if old is not None and plan.stamp <= old.stamp:
            st.out_of_order += 1
            return False, []
        if old is None and len(self.latest) >= self.max_vehicles:
            self._reject_locked("too_many", f"more than {self.max_vehicles} vehicles")
            return False, []
        self.latest[vid] = plan
        st.accepted += 1
        said = [] if old is not None else [("heard", {"vehicle": vid, "phase": plan.phase,
                                                      "priority": plan.priority, "radius_m": plan.radius_m})]
        if vid not in st.delays and len(st.delays) >= self.max_vehicles:
            return True, said
        d = st.delays.setdefault(vid, _Delay())
        d.add(now - plan.stamp)
        warn = self._clock_warning(vid, d)
        return True, said + ([warn] if warn is not None else [])

    def _clock_warning(self, vid: str, d: _Delay) -> tuple[str, dict[str, Any]] | None:
        """Once per neighbour and kind: its clock provably ahead by more than the bound, or its
        plans always later than the bound (network or clocks)."""
        bound = self.cfg.clock_offset_bound_s
        if d.n < MIN_SAMPLES_FOR_WARNING:
            return None
        kind = "clock_ahead" if d.min_s < -bound else "clock_late" if d.min_s > bound else ""
        if not kind or kind in d.told:
            return None
        d.told.add(kind)
        return kind, {"vehicle": vid, "min_delay_s": round(d.min_s, 4), "bound_s": bound}

    def plans(self, t_wall: float) -> list[VehiclePlan]:
        """The latest plan of each other vehicle, those older than timeout_s removed (and counted)."""
        with self.lock:
            stale = [k for k, p in self.latest.items() if t_wall - p.stamp > self.cfg.timeout_s]
            for k in stale:
                del self.latest[k]
            self.stats.dropped_stale += len(stale)
            out = list(self.latest.values())
        if self.on_event is not None:
            for k in stale:
                self.on_event("lost", {"vehicle": k, "timeout_s": self.cfg.timeout_s})
        return out

    def count(self) -> int:
        with self.lock:
            return len(self.latest)

    def stats_dict(self) -> dict[str, Any]:
        with self.lock:
            return self.stats.as_dict(len(self.latest))

    def _reject(self, cause: str, detail: str) -> None:
        with self.lock:
            self._reject_locked(cause, detail)

    def _reject_locked(self, cause: str, detail: str) -> None:
        self.stats.rejected[cause] += 1
        first = cause not in self._logged
        self._logged.add(cause)
        if first:
            log.warning("vehicle plans: rejected (%s): %s (further ones counted, not logged)", cause, detail[:120])
