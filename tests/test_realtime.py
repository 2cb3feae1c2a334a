"""The control loop's claim on a CPU (app/realtime.py): the decision on faked system calls,
the real calls on a thread, the loop's loop_sched event, and the daemon in loopback saying
what its loop thread got, checked against the kernel's own account (/proc)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.app.config import FlightConfig, LoopConfig, load_config
from smpc_offboard.app.loop import ControlLoop, sched_event
from smpc_offboard.app.policy import Phase, TickPolicy
from smpc_offboard.app.realtime import (
    LinuxSched,
    RealtimePolicy,
    RealtimeRefused,
    SchedOutcome,
    SchedRequest,
    check_required,
    claim_cpu,
    lower_others,
)
from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.tomlconf import ConfigError
from smpc_offboard.contracts.types import VehicleState
from tests.fakes import FakeClock
from tests.flight import LoopbackFlight
from tools.procs import REPO_ROOT, spawn_child

TID = 4242


@dataclass
class FakeSched:
    """A kernel that grants what its limits allow: `privileged` as root or CAP_SYS_NICE."""

    privileged: bool = True
    rtprio: int = 0          # RLIMIT_RTPRIO
    floor: int = 20          # the lowest nice without privilege (20 - RLIMIT_NICE)
    nice_now: int = 0        # every thread's nice, until set
    pin_ok: bool = True
    calls: list[tuple[object, ...]] = field(default_factory=list)
    nices: dict[int, int] = field(default_factory=dict)

    def set_realtime(self, tid: int, policy: RealtimePolicy, priority: int) -> None:
        self.calls.append(("rt", tid, policy, priority))
        if not self.privileged and priority > self.rtprio:
            raise PermissionError(1, "Operation not permitted")

    def set_nice(self, tid: int, nice: int) -> None:
        self.calls.append(("nice", tid, nice))
        if not self.privileged and nice < self.floor:
            raise PermissionError(13, "Permission denied")
        self.nices[tid] = nice

    def nice(self, tid: int) -> int:
        return self.nices.get(tid, self.nice_now)

    def rtprio_limit(self) -> int:
        return self.rtprio

    def nice_floor(self) -> int:
        return self.floor  # RLIMIT_NICE's: a privileged thread is not held to it

    def set_cpus(self, tid: int, cpus: frozenset[int]) -> None:
        self.calls.append(("cpus", tid, tuple(sorted(cpus))))
        if not self.pin_ok:
            raise OSError(22, "Invalid argument")

    def threads(self) -> list[int]:
        return [1, TID, 7]


# --- the decision ----------------------------------------------------------------------------
def test_permitted_real_time_is_taken_at_the_priority_asked_for_and_nothing_else_changes() -> None:
    k = FakeSched()
    got = claim_cpu(SchedRequest(priority=12), TID, k)
    assert got == SchedOutcome("fifo", 12, None, (), "") and got.realtime
    assert k.calls == [("rt", TID, "fifo", 12)]
    assert claim_cpu(SchedRequest(policy="rr", priority=3), TID, FakeSched()).got == "rr"


def test_an_rtprio_limit_below_the_priority_gives_the_limits_priority_and_says_so() -> None:
    k = FakeSched(privileged=False, rtprio=5)
    got = claim_cpu(SchedRequest(priority=10), TID, k)
    assert (got.got, got.priority) == ("fifo", 5) and "RLIMIT_RTPRIO 5" in got.why
    assert k.calls == [("rt", TID, "fifo", 10), ("rt", TID, "fifo", 5)]


def test_refused_real_time_falls_back_to_the_nice_the_limit_permits() -> None:
    got = claim_cpu(SchedRequest(fallback_nice=-10), TID, FakeSched(privileged=False, floor=-15))
    assert (got.got, got.nice, got.priority) == ("nice", -10, None)
    assert "SCHED_FIFO refused: Operation not permitted" in got.why
    part = claim_cpu(SchedRequest(fallback_nice=-10), TID, FakeSched(privileged=False, floor=-4))
    assert (part.got, part.nice) == ("nice", -4) and "nice -10 beyond RLIMIT_NICE: -4" in part.why


def test_a_privileged_thread_gets_its_nice_whatever_rlimit_nice_says() -> None:
    """Root's RLIMIT_NICE is 0 (floor 20) but CAP_SYS_NICE is not held to it."""
    k = FakeSched(privileged=True, floor=20)
    assert claim_cpu(SchedRequest(mode="nice"), TID, k) == SchedOutcome("nice", None, -10)
    assert k.calls == [("nice", TID, -10)]


def test_refused_real_time_and_no_nice_allowed_leaves_the_thread_and_says_why() -> None:
    k = FakeSched(privileged=False, floor=20, nice_now=0)
    got = claim_cpu(SchedRequest(), TID, k)
    assert (got.got, got.nice) == ("none", 0) and not got.realtime
    assert "nice -10 refused: Permission denied" in got.why and k.nices == {}


def test_required_real_time_refused_raises_naming_the_fix() -> None:
    with pytest.raises(RealtimeRefused, match="SCHED_FIFO refused.*CAP_SYS_NICE"):
        claim_cpu(SchedRequest(mode="required"), TID, FakeSched(privileged=False))
    assert claim_cpu(SchedRequest(mode="required"), TID, FakeSched()).got == "fifo"


def test_nice_mode_only_lowers_the_nice() -> None:
    k = FakeSched()
    got = claim_cpu(SchedRequest(mode="nice", fallback_nice=-7), TID, k)
    assert got == SchedOutcome("nice", None, -7, (), "") and k.calls == [("nice", TID, -7)]


def test_off_touches_nothing() -> None:
    k = FakeSched()
    assert claim_cpu(SchedRequest(mode="off", cpus=(1,)), TID, k) == SchedOutcome("off")
    assert k.calls == []


def test_pinning_is_applied_or_its_refusal_said_without_losing_real_time() -> None:
    k = FakeSched()
    assert claim_cpu(SchedRequest(cpus=(1, 0, 1)), TID, k).cpus == (0, 1)
    assert k.calls[0] == ("cpus", TID, (0, 1))
    got = claim_cpu(SchedRequest(cpus=(7,)), TID, FakeSched(pin_ok=False))
    assert got.got == "fifo" and got.cpus == () and "pinning to CPUs [7] refused" in got.why


def test_the_other_threads_nice_is_lowered_and_the_loops_left_alone() -> None:
    k = FakeSched()
    assert lower_others(-5, TID, k) == (2, "")
    assert [c for c in k.calls if c[0] == "nice"] == [("nice", 1, -5), ("nice", 7, -5)]
    assert lower_others(0, TID, FakeSched()) == (0, "")
    n, why = lower_others(-5, TID, FakeSched(privileged=False, floor=0))
    assert n == 0 and "others' nice -5: Permission denied" in why
    k = FakeSched()
    got = claim_cpu(SchedRequest(others_nice=-5), TID, k)
    assert (got.got, got.others_lowered, got.why) == ("fifo", 2, "") and k.nices == {1: -5, 7: -5}
    assert claim_cpu(SchedRequest(mode="off", others_nice=-5), TID, FakeSched()) == SchedOutcome("off")


def test_check_required_refuses_at_start_up_only_for_required() -> None:
    check_required(SchedRequest(mode="auto"), FakeSched(privileged=False))
    check_required(SchedRequest(mode="required"), FakeSched())
    k = FakeSched(privileged=False)
    with pytest.raises(RealtimeRefused):
        check_required(SchedRequest(mode="required"), k)
    assert k.calls and k.calls[0][1] != threading.get_native_id()  # tried on a thread of its own


def test_the_config_keys_are_checked_by_name(tmp_path: Path) -> None:
    cfg = load_config(None, [("scenario", "scenarios/short.toml"), ("loop.realtime", "required"),
                             ("loop.realtime_priority", 20), ("loop.cpus", [1])])
    req = SchedRequest.of(cfg.loop)
    assert (req.mode, req.policy, req.priority, req.fallback_nice, req.cpus) == ("required", "fifo", 20, -10, (1,))
    for key, bad in (("loop.realtime", "sometimes"), ("loop.realtime_priority", 0),
                     ("loop.realtime_policy", "deadline"), ("loop.fallback_nice", 5)):
        with pytest.raises(ConfigError) as e:
            load_config(None, [("scenario", "scenarios/short.toml"), (key, bad)])
        assert [k for k, _ in e.value.problems] == [key]


# --- the real calls --------------------------------------------------------------------------
def _policy_and_priority(tid: int) -> tuple[int, int]:
    """(policy, rt_priority) of a thread, from the kernel (/proc/.../stat fields 41 and 40)."""
    with open(f"/proc/self/task/{tid}/stat") as fh:
        rest = fh.read().rsplit(")", 1)[1].split()
    return int(rest[38]), int(rest[37])


def _may_realtime() -> bool:
    return LinuxSched().rtprio_limit() >= 1 or os.geteuid() == 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux scheduling")
def test_linux_sched_sets_one_thread_only_and_its_children_do_not_inherit() -> None:
    """On this machine for real: FIFO on a thread of its own (when permitted, else refused
    with PermissionError); the process's other threads keep theirs."""
    seen: dict[str, object] = {}

    def body() -> None:
        tid = threading.get_native_id()
        try:
            LinuxSched().set_realtime(tid, "fifo", 1)
        except PermissionError as e:
            seen["refused"] = e
            return
        seen["mine"] = _policy_and_priority(tid)
        seen["flags"] = os.sched_getscheduler(tid)
        inner = threading.Thread(target=lambda: seen.update(child=_policy_and_priority(threading.get_native_id())))
        inner.start()
        inner.join()

    th = threading.Thread(target=body)
    th.start()
    th.join()
    if not _may_realtime():
        assert isinstance(seen.get("refused"), PermissionError)
        return
    assert seen["mine"] == (os.SCHED_FIFO, 1)
    assert seen["child"] == (os.SCHED_OTHER, 0)  # SCHED_RESET_ON_FORK
    assert _policy_and_priority(threading.get_native_id()) == (os.SCHED_OTHER, 0)


# --- the loop says what it got ----------------------------------------------------------------
class NoVehicle:
    def state(self) -> tuple[VehicleState | None, float]:
        return None, float("inf")

    def mode(self) -> tuple[str, bool, float]:
        return "POSCTL", False, 0.0

    def landed_state(self) -> int | None:
        return None

    def position_received_mono(self) -> float:
        return 0.0

    def send_attitude_target(self, q_ned_frd: np.ndarray, thrust: float, rates_frd: np.ndarray | None = None) -> None:
        raise AssertionError("nothing is sent while passive")


def _loop(cfg: LoopConfig, sched: FakeSched, events: list[Event],
          ticked: threading.Event | None = None) -> ControlLoop:
    return ControlLoop(TickPolicy(cfg, FlightConfig(), 0.5, 10.0), NoVehicle(), cfg, phase=lambda: Phase.PASSIVE,
                       stopping=lambda: False, on_output=lambda o: ticked.set() if ticked is not None else None,
                       emit=events.append, sched_os=sched)


def test_the_loop_claims_its_cpu_on_its_own_thread_before_ticking_and_says_so() -> None:
    events: list[Event] = []
    k = FakeSched(privileged=False, floor=-20)
    ticked = threading.Event()
    loop = _loop(LoopConfig(rate_hz=200.0), k, events, ticked)
    th = loop.start()
    try:
        assert ticked.wait(10.0), "no tick within 10 s"   # a first tick, then stop (not a race with it)
        assert th.name == "control-loop" and th.is_alive()
        assert k.calls[0] == ("rt", th.native_id, "fifo", 10)  # the loop's own thread
        assert events[0].kind == "loop_sched" and events[0].severity == "warning"
        assert (events[0]["policy"], events[0]["nice"]) == ("nice", -10)
    finally:
        loop.stop()
        th.join(5.0)
    assert not th.is_alive() and loop.stats.ticks >= 1 and loop.stats.summary()["sched"] == "nice"


def test_required_and_refused_the_loop_never_ticks() -> None:
    events: list[Event] = []
    loop = _loop(LoopConfig(realtime="required"), FakeSched(privileged=False), events)
    with pytest.raises(RealtimeRefused):
        loop.start()
    assert loop.stats.ticks == 0 and events == []


@pytest.mark.parametrize(("got", "severity", "text"), [
    (SchedOutcome("fifo", 10), "info", "SCHED_FIFO priority 10"),
    (SchedOutcome("off"), "info", "as the system runs it (loop.realtime = off)"),
    (SchedOutcome("nice", None, -10, (1,)), "info", "nice -10, not real-time, on CPUs [1]"),
    (SchedOutcome("fifo", 5, None, (), "priority 10 above RLIMIT_RTPRIO 5"), "warning",
     "SCHED_FIFO priority 5 (priority 10 above RLIMIT_RTPRIO 5)"),
    (SchedOutcome("none", None, 0, (), "SCHED_FIFO refused: x"), "warning",
     "not real-time, nice 0 as it was (SCHED_FIFO refused: x)"),
])
def test_the_event_warns_when_the_thread_got_less_than_asked(got: SchedOutcome, severity: str, text: str) -> None:
    e = sched_event(1.0, got)
    assert (e.severity, e.text) == (severity, f"control loop thread: {text}")


# --- the daemon in loopback --------------------------------------------------------------------
def _kernel_view(pid: int) -> dict[int, tuple[int, int, int]]:
    """Every thread of a process: tid -> (policy, rt_priority, nice) as the kernel has them."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as fh:
            rest = fh.read().rsplit(")", 1)[1].split()
        out[int(tid)] = (int(rest[38]), int(rest[37]), int(rest[16]))
    return out


def _check_against_kernel(ev: Event, pid: int) -> None:
    threads = _kernel_view(pid)
    rt = {t: v for t, v in threads.items() if v[0] in (os.SCHED_FIFO, os.SCHED_RR)}
    if ev["policy"] in ("fifo", "rr"):
        assert len(rt) == 1, threads  # the loop's thread alone
        (pol, prio, _), = rt.values()
        assert pol == (os.SCHED_FIFO if ev["policy"] == "fifo" else os.SCHED_RR) and prio == ev["priority"]
    else:
        assert rt == {}, threads
        if ev["policy"] == "nice":
            assert sum(v[2] == ev["nice"] for v in threads.values()) == 1, threads


def _loop_sched(f: LoopbackFlight) -> Event:
    """The daemon's loop_sched event: said by the loop's thread once it has claimed its CPU,
    which it keeps until the daemon stops."""
    assert f.daemon is not None
    return f.daemon.wait_event("loop_sched", 60.0)


@pytest.mark.loopback
def test_the_daemon_says_what_scheduling_its_loop_got_as_the_kernel_has_it(tmp_path: Path) -> None:
    with LoopbackFlight(tmp_path, daemon_args=["--shadow"], start_publisher=False) as f:
        ev = _loop_sched(f)
        assert f.daemon is not None
        _check_against_kernel(ev, f.daemon.pid)
        f.daemon.send_signal(signal.SIGTERM)
        assert f.wait_daemon_exit(20.0) == 0
    if _may_realtime():  # root, CAP_SYS_NICE or an rtprio limit: the default takes real time
        assert ev["policy"] == "fifo" and ev.severity == "info"
    summary = f.summary()
    assert summary is not None and summary["sched"] == ev["policy"]


@pytest.mark.loopback
def test_a_daemon_refused_real_time_says_so_and_runs_on(tmp_path: Path) -> None:
    with LoopbackFlight(tmp_path, start_daemon=False, start_publisher=False) as f:
        p = f.ports
        daemon = f.kids.add(spawn_child("smpc-offboard", "tests.no_realtime", [
            "smpc_offboard", "run", "--scenario", f.scenario, "--connection", f"udpin:127.0.0.1:{p.off_remote}",
            "--zenoh-listen", f.endpoint, "--log", str(f.log), "--shadow"]))
        f.daemon = daemon
        daemon.wait_ready(60.0)
        ev = _loop_sched(f)
        _check_against_kernel(ev, daemon.pid)
        daemon.send_signal(signal.SIGTERM)
        assert f.wait_daemon_exit(20.0) == 0
    assert ev["policy"] in ("nice", "none") and ev.severity == "warning"
    assert "SCHED_FIFO refused" in ev["why"]


@pytest.mark.loopback  # a child process: with the others (conftest)
def test_required_real_time_refused_exits_2_naming_the_key_before_waiting_for_a_vehicle(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "tests.no_realtime", "smpc_offboard", "run", "--scenario",
                        "scenarios/short.toml", "--no-zenoh", "--log", str(tmp_path / "x.mcap"),
                        "--connection", "udpin:127.0.0.1:0", "--set", "loop.realtime=required"],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr[-1500:]
    assert "loop.realtime = required" in p.stderr and "SCHED_FIFO refused" in p.stderr
    assert "Traceback" not in p.stderr


# --- how late the ticks start ------------------------------------------------------------------
class OversleepingClock(FakeClock):
    """Time that a tick does not move and each sleep overshoots by `extra_s` (a thread woken
    late, or kept waiting for the interpreter); the loop is stopped once they are used up."""

    def __init__(self, loop_stop: list[ControlLoop], extra_s: list[float]) -> None:
        super().__init__(100.0, 0.0, 1.7e9)
        self.extra_s, self.loop_stop = extra_s, loop_stop

    def sleep(self, seconds: float) -> None:
        self.t += seconds + (self.extra_s.pop(0) if self.extra_s else 0.0)
        if not self.extra_s:
            self.loop_stop[0].stop()


def test_a_tick_woken_late_is_an_overrun_that_says_how_late() -> None:
    """Ticks take no time here: the overrun is the sleep's, and late_ms says so."""
    holder: list[ControlLoop] = []
    clock = OversleepingClock(holder, [0.0] * 10 + [0.025] + [0.0] * 10)
    events: list[Event] = []
    cfg = LoopConfig(rate_hz=50.0)
    loop = ControlLoop(TickPolicy(cfg, FlightConfig(), 0.5, 10.0), NoVehicle(), cfg, phase=lambda: Phase.PASSIVE,
                       stopping=lambda: False, on_output=lambda o: None, emit=events.append, clock=clock)
    holder.append(loop)
    loop.run()
    over = [e for e in events if e.kind == "overrun"]
    assert loop.stats.overruns == 1 and len(over) == 1
    assert over[0]["tick_ms"] == 0.0 and over[0]["late_ms"] == pytest.approx(25.0)
    late = loop.stats.late_ms
    assert len(late) == loop.stats.ticks - 5 and late.percentile(100) == pytest.approx(25.0, rel=0.003)
    assert loop.stats.summary()["late_ms_p50"] == pytest.approx(late.LO_MS)  # the others on time
