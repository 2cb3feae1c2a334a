"""The control loop: gathers the policy's inputs from the link and the obstacle feed, runs
the policy (policy.py) and carries out what it says: send, log, view, publish.

Time comes from an injected Clock, so a test steps the loop tick by tick (`tick_once`) with
a manual clock and a fake vehicle; `start()` is the real thing: `run()` on a thread of its
own, which first claims a CPU (realtime.py: real-time scheduling when permitted) and says what
it got in a loop_sched event, then ticks at a fixed rate on the monotonic clock (re-phased
after an overrun, never a burst to catch up).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from smpc_offboard.app import events as ev
from smpc_offboard.app.config import LoopConfig
from smpc_offboard.app.gate import NoGate
from smpc_offboard.app.guide_worker import GuideWorker
from smpc_offboard.app.policy import Phase, TickInput, TickOutput, TickPolicy
from smpc_offboard.app.realtime import (
    LinuxSched,
    RealtimeRefused,
    SchedOs,
    SchedOutcome,
    SchedRequest,
    claim_cpu,
)
from smpc_offboard.contracts import wire
from smpc_offboard.contracts.events import Event, Severity
from smpc_offboard.contracts.types import ObstaclePrediction, Setpoint, VehiclePlan, VehicleState
from smpc_offboard.core import frames

log = logging.getLogger(__name__)
class Timings:
    """Durations (ms) in constant memory, for a flight of any length: a histogram of
    log-spaced bins (1 us to 100 s, 0.25 % wide: percentiles to within 0.25 %), the count and
    the last value. (A deque of every sample grew the daemon by 0.4 MB a minute.)"""

    LO_MS, HI_MS, BINS = 1e-3, 1e5, 7400

    def __init__(self) -> None:
        self.counts = np.zeros(self.BINS + 2, dtype=np.int64)   # [under, bins..., over]
        self.n = 0
        self.last = math.nan
        self._scale = self.BINS / math.log(self.HI_MS / self.LO_MS)

    def append(self, ms: float) -> None:
        if not math.isfinite(ms):
            return
        self.n += 1
        self.last = ms
        if ms < self.LO_MS:
            i = 0
        elif ms >= self.HI_MS:
            i = self.BINS + 1
        else:
            i = 1 + int(math.log(ms / self.LO_MS) * self._scale)
        self.counts[i] += 1

    def __len__(self) -> int:
        return self.n

    def percentile(self, q: float) -> float:
        """The q-th percentile (the geometric centre of its bin)."""
        if self.n == 0:
            return math.nan
        rank = q / 100.0 * (self.n - 1)
        i = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        if i == 0:
            return self.LO_MS
        if i >= self.BINS + 1:
            return self.HI_MS
        return self.LO_MS * math.exp((i - 0.5) / self._scale)


class Clock(Protocol):
    def monotonic(self) -> float: ...
    def wall(self) -> float: ...
    def perf(self) -> float: ...
    def sleep(self, seconds: float) -> None: ...


class SystemClock:
    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()

    def perf(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


class VehiclePort(Protocol):
    """What the loop needs of the vehicle link (VehicleLink has it)."""

    def state(self) -> tuple[VehicleState | None, float]: ...
    def mode(self) -> tuple[str, bool, float]: ...
    def landed_state(self) -> int | None: ...
    def position_received_mono(self) -> float: ...
    def send_attitude_target(self, q_ned_frd: np.ndarray, thrust: float,
                             rates_frd: np.ndarray | None = None) -> None: ...


class FeedPort(Protocol):
    """What the loop needs of the obstacle feed (ObstacleFeed has it)."""

    def predictions(self, t: float, stage_offsets_s: np.ndarray, near_enu_m: np.ndarray | None = None,
                    max_obstacles: int | None = None) -> list[ObstaclePrediction]: ...
    def accept_age_s(self, now_mono: float) -> float | None: ...
    def snapshot(self, t: float) -> list[tuple[str, float, np.ndarray, np.ndarray]]: ...
    def truth_snapshot(self) -> dict[str, tuple[tuple[float, float], float]]: ...


class FleetPort(Protocol):
    """What the loop needs of the other vehicles' plans (io.fleet.PlanFeed has it)."""

    def plans(self, t_wall: float) -> list[VehiclePlan]: ...


def rss_mb() -> float:
    """This process's resident memory now (Linux /proc; the peak elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    fallbacks: int = 0
    hard_limited: int = 0   # ticks whose command limits.py clipped (speed or box)
    risk_spent: float = 0.0  # risk = flight: the controller's expected collision steps so far
    stale_events: int = 0
    sent: int = 0
    tick_failures: int = 0
    sched: str = ""   # the scheduling the loop's thread got (realtime.Got)
    solve_ms: Timings = field(default_factory=Timings)
    step_ms: Timings = field(default_factory=Timings)
    tick_ms: Timings = field(default_factory=Timings)
    latency_ms: Timings = field(default_factory=Timings)
    late_ms: Timings = field(default_factory=Timings)  # a tick's start after its due time: the wake-up and the GIL

    def summary(self) -> dict[str, Any]:
        def pct(v: Timings, q: float) -> float | None:
            return round(v.percentile(q), 3) if len(v) else None

        out: dict[str, Any] = {"ticks": self.ticks, "tick_overruns": self.overruns, "setpoints_sent": self.sent,
                               "fallbacks": self.fallbacks, "hard_limited": self.hard_limited,
                               "risk_spent": round(self.risk_spent, 5), "stale_events": self.stale_events,
                               "tick_failures": self.tick_failures, "sched": self.sched}
        for name in ("solve_ms", "step_ms", "tick_ms", "latency_ms", "late_ms"):
            v = getattr(self, name)
            out[f"{name}_p50"], out[f"{name}_p99"] = pct(v, 50), pct(v, 99)
        return out


class ControlLoop:
    def __init__(self, policy: TickPolicy, vehicle: VehiclePort, cfg: LoopConfig, *,
                 phase: Callable[[], Phase], stopping: Callable[[], bool],
                 on_output: Callable[[TickOutput], None], emit: Callable[[Event], None],
                 feed: FeedPort | None = None, clock: Clock | None = None, shadow: bool = False,
                 record: Callable[[dict[str, Any]], None] | None = None,
                 view: Any = None, publish: Callable[[str, bytes], None] | None = None,
                 gate: Any = None, sched_os: SchedOs | None = None, fleet: FleetPort | None = None) -> None:
        self.policy, self.vehicle, self.cfg, self.feed, self.fleet = policy, vehicle, cfg, feed, fleet
        self.clock = clock or SystemClock()
        self.phase, self.stopping, self.on_output, self.emit = phase, stopping, on_output, emit
        self.shadow = shadow
        self.record, self.view, self.publish = record, view, publish
        self.stats = LoopStats()
        self.last_result: Any = None
        self._k = 0
        self._last_pub = -math.inf
        self._last_step_ms = math.nan
        self._stop = threading.Event()
        self.gate = gate if gate is not None else NoGate()
        self.guides = GuideWorker(self.gate)
        self.sched_os: SchedOs = sched_os or LinuxSched()
        self.sched: SchedOutcome | None = None
        self._claimed = threading.Event()
        self._refused: RealtimeRefused | None = None

    # --- one tick ------------------------------------------------------------------------
    def tick_once(self) -> TickOutput:
        clock, cfg, stats = self.clock, self.cfg, self.stats
        t_mono, t_wall = clock.monotonic(), clock.wall()
        phase = self.phase()
        st, age = self.vehicle.state()
        mode, _armed, _ = self.vehicle.mode()
        fl = self.policy.flight
        preds: list[ObstaclePrediction] = []
        feed_age = None
        if self.feed is not None and fl is not None and phase.controlling:
            preds = self.feed.predictions(t_wall, fl.controller.stage_offsets_s,
                                          None if st is None else st.pos_enu_m, fl.controller.cfg.max_obstacles)
            feed_age = self.feed.accept_age_s(t_mono) if preds else None
        guide = self.guides.take(fl.controller) if fl is not None else None
        near = self.fleet.plans(t_wall) if self.fleet is not None and phase.controlling else []
        inp = TickInput(t_mono, t_wall, phase, st, age, mode, self.vehicle.landed_state(), preds, feed_age,
                        self.stopping(), self._last_step_ms, guide, near)
        t0 = clock.perf()
        out = self.policy.tick(inp)
        if out.guide_request is not None and fl is not None:
            self.guides.submit(fl.controller, out.guide_request)  # planned beside the loop (guide_worker.py)
        if out.result is not None:
            self._last_step_ms = (clock.perf() - t0) * 1e3  # the policy's tick: the SMPC's step and little else
            self.last_result = out.result
            d = out.result.diagnostics
            stats.solve_ms.append(d.solve_time_s * 1e3)
            stats.step_ms.append(self._last_step_ms)
            stats.fallbacks += d.fallback != "none"
            stats.hard_limited += bool(d.hard_limit)
            stats.risk_spent = d.risk_spent
        stats.stale_events += out.stale_started
        if out.setpoint is not None and not self.shadow:
            self._send(out.setpoint)
            if out.result is not None:
                stats.latency_ms.append((clock.monotonic() - self.vehicle.position_received_mono()) * 1e3)
        for e in out.events:
            self.emit(e)
        self.on_output(out)
        # log, view and publish (queued: off this thread)
        to_log = self.record is not None and self._k % cfg.log_every == 0
        to_view = self.view is not None and self.view.due(t_wall)  # the viewer's rate, not the tick's
        if out.plan is not None and self.publish is not None:   # fleet.plan_hz: the others fly by it
            self.publish("plan", wire.encode_plan(out.plan))
        if st is not None and (to_log or to_view):
            rec = self.tick_record(t_wall, phase, st, age, out, preds, near)
            if to_log and self.record is not None:
                self.record(rec)
            if to_view:
                self.view.offer(rec)
        if st is not None and self.publish is not None and t_mono - self._last_pub >= 1.0 / cfg.publish_hz:
            self._last_pub = t_mono
            self.publish("state", wire.encode_vehicle_state(t_wall, st.pos_enu_m, st.vel_enu_m_s, mode, _armed))
            if self.feed is not None:
                self.publish("tracks", wire.encode_tracks(t_wall, self.feed.snapshot(t_wall)))
        self._k += 1
        return out

    def _send(self, sp: Setpoint) -> None:
        rates = None if sp.rates_flu_rad_s is None else frames.flu_to_frd(sp.rates_flu_rad_s)
        self.vehicle.send_attitude_target(frames.q_enu_flu_to_ned_frd(sp.q_enu_flu), sp.thrust_normalized, rates)
        self.stats.sent += 1

    def tick_record(self, t: float, phase: Phase, st: VehicleState, age: float, out: TickOutput,
                    preds: Sequence[ObstaclePrediction], near: Sequence[VehiclePlan] = ()) -> dict[str, Any]:
        """The flight log's /smpc/tick record (and the live view's input)."""
        rec: dict[str, Any] = {"t": t, "phase": phase.value, "age_s": round(age, 4),
                               "state": {"pos": st.pos_enu_m, "vel": st.vel_enu_m_s, "q": st.q_enu_flu,
                                         "armed": st.armed, "mode": st.mode}}
        r = out.result
        if r is not None:
            d = r.diagnostics
            rec["setpoint"] = {"q": r.setpoint.q_enu_flu, "thrust_n": r.setpoint.thrust_n,
                               "thrust": r.setpoint.thrust_normalized}
            rec["plan"] = np.round(r.plan.positions_enu_m, 3)
            rec["diag"] = {"status": d.status, "ok": d.ok, "iter": d.iterations, "solve_ms": d.solve_time_s * 1e3,
                           "step_ms": round(self._last_step_ms, 4),
                           "fallback": d.fallback, "rows": d.obstacle_rows_active, "slack": d.obstacle_slack_max,
                           "soft": d.soft_slack_max, "progress": d.progress_s, "ref": d.reference_enu_m,
                           "integral": d.integral, "risk_spent": d.risk_spent, "step_risk": d.step_risk}
        truth = self.feed.truth_snapshot() if self.feed is not None else {}
        if truth:
            rec["truth"] = [{"id": k, "pos": v[0], "r": v[1]} for k, v in truth.items()]
        if preds:
            pos = st.pos_enu_m[:2]
            rec["tracks"] = [{"id": p.obstacle_id, "r": p.radius_m, "mean": p.means_enu_m[0], "cov": p.covs_enu_m2[0],
                              "clearance": float(np.linalg.norm(pos - p.means_enu_m[0]) - p.radius_m),
                              "source": p.source, **({"modes": dict(p.mode_probabilities)} if p.mode_probabilities
                                                     else {})} for p in preds]
        if near:   # the other vehicles, as their latest plans say (the scene draws them)
            rec["vehicles"] = [{"id": p.vehicle_id, "r": p.radius_m, "phase": p.phase, "age_s": round(t - p.stamp, 3),
                                "plan": np.round(p.positions_enu_m, 2), "cov": p.covs_enu_m2[0]} for p in near]
        return rec

    # --- the thread ------------------------------------------------------------------------
    def _window_stats(self, window: list[float], t0: float, overruns0: int) -> None:
        """The loop_stats event: the ticks of the last stats window (and the process's RSS)."""
        a = np.asarray(window)
        self.emit(ev.LOOP_STATS(self.clock.wall(), window_s=self.clock.monotonic() - t0, ticks=len(a),
                                tick_ms_p50=float(np.percentile(a, 50)), tick_ms_p99=float(np.percentile(a, 99)),
                                tick_ms_max=float(a.max()), overruns=self.stats.overruns - overruns0,
                                rss_mb=rss_mb()))

    def start(self) -> threading.Thread:
        """run() on a thread of its own ("control-loop"), once that thread has claimed its CPU;
        raises RealtimeRefused (the thread ended, nothing ticked) when loop.realtime is
        "required" and real time was refused."""
        th = threading.Thread(target=self._claim_and_run, name="control-loop", daemon=True)
        th.start()
        self._claimed.wait()
        if self._refused is not None:
            th.join()
            raise self._refused
        if self.sched is None:  # a bug in the claim: its traceback is on stderr
            raise RuntimeError("the control loop's thread failed before its first tick")
        return th

    def _claim_and_run(self) -> None:
        try:
            self.sched = claim_cpu(SchedRequest.of(self.cfg), threading.get_native_id(), self.sched_os)
            self.stats.sched = self.sched.got
            self.emit(sched_event(self.clock.wall(), self.sched))
        except RealtimeRefused as e:
            self._refused = e
            return
        finally:  # start() waits for this, whatever happened
            self._claimed.set()
        self.run()

    def run(self) -> None:
        self.guides.start()
        clock, stats = self.clock, self.stats
        period = 1.0 / self.cfg.rate_hz
        next_t = clock.monotonic()
        window: list[float] = []
        w_t0, w_over = next_t, 0
        while not self._stop.is_set():
            due, next_t = next_t, next_t + period
            t0 = clock.monotonic()
            try:
                with self.gate.tick():
                    self.tick_once()
            except Exception as e:  # never stop the stream on a bug: say it and keep the failsafes
                stats.tick_failures += 1
                if stats.tick_failures <= 10 or stats.tick_failures % 100 == 0:
                    self.emit(ev.TICK_FAILED(clock.wall(), error=f"{type(e).__name__}: {e}"))
                    log.debug("%s", traceback.format_exc())
            dt = clock.monotonic() - t0
            stats.ticks += 1
            if stats.ticks > 5:
                stats.tick_ms.append(dt * 1e3)
                stats.late_ms.append((t0 - due) * 1e3)
                window.append(dt * 1e3)
            if self.cfg.stats_every_s > 0 and clock.monotonic() - w_t0 >= self.cfg.stats_every_s and window:
                self._window_stats(window, w_t0, w_over)
                window, w_t0, w_over = [], clock.monotonic(), stats.overruns
            wait = next_t - clock.monotonic()
            if wait < 0:
                stats.overruns += 1
                n = stats.overruns
                if n <= 10 or n % 100 == 0:  # say when and how long, without flooding the log
                    self.emit(ev.OVERRUN(clock.wall(), count=n, tick_ms=dt * 1e3, period_ms=period * 1e3,
                                         step_ms=self._last_step_ms, phase=self.phase().value,
                                         late_ms=(t0 - due) * 1e3))
                next_t = clock.monotonic()  # re-phase
            else:
                clock.sleep(wait)

    def stop(self) -> None:
        self._stop.set()
        self.guides.stop()


def sched_event(t: float, got: SchedOutcome) -> Event:
    """The loop_sched event: a warning when the thread got less than it asked for."""
    desc = {"fifo": f"SCHED_FIFO priority {got.priority}", "rr": f"SCHED_RR priority {got.priority}",
            "nice": f"nice {got.nice}, not real-time", "none": f"not real-time, nice {got.nice} as it was",
            "off": "as the system runs it (loop.realtime = off)"}[got.got]
    pinned = f", on CPUs {list(got.cpus)}" if got.cpus else ""
    pinned += f", {got.others_lowered} other threads' nice lowered" if got.others_lowered else ""
    why = f" ({got.why})" if got.why else ""
    severity: Severity = "warning" if got.why else "info"
    return ev.LOOP_SCHED(t, severity, policy=got.got, detail=f"{desc}{pinned}{why}", priority=got.priority,
                         nice=got.nice, cpus=list(got.cpus), others_lowered=got.others_lowered, why=got.why)
