"""The control loop's claim on a CPU: real-time scheduling for its thread, else a lower nice.

A companion computer runs perception beside the daemon. Under the normal scheduler (CFS) a
tick that wakes while a CPU-bound process holds the core waits for its turn, several ms; a
SCHED_FIFO (or SCHED_RR) thread takes the core at once. Only the control loop's thread is
raised, at a modest priority, with SCHED_RESET_ON_FORK so that nothing it starts inherits
it; the daemon's other threads stay as they are. Linux's real-time throttling
(kernel.sched_rt_runtime_us, 95 % by default) leaves the rest of the machine a share even
if the loop ran away.

Permission: root, CAP_SYS_NICE, or an RLIMIT_RTPRIO limit (`ulimit -r`, systemd's
LimitRTPRIO=) give real-time scheduling; a priority above the limit is lowered to it. A
negative nice needs CAP_SYS_NICE or RLIMIT_NICE likewise. `loop.realtime`:
"auto" takes what is permitted and says so (a warning when it got less than real time),
"required" refuses to fly without it, "nice" only lowers the thread's nice, "off" leaves the
thread as it is.

`claim_cpu` is the decision, on an injected `SchedOs` (tests fake the system calls).
"""

from __future__ import annotations

import os
import resource
import threading
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal, Protocol

if TYPE_CHECKING:
    from smpc_offboard.app.config import LoopConfig

RealtimeMode = Literal["auto", "off", "required", "nice"]
RealtimePolicy = Literal["fifo", "rr"]
Got = Literal["fifo", "rr", "nice", "none", "off"]


class RealtimeRefused(RuntimeError):
    """loop.realtime = "required" and the system refused real-time scheduling."""


class SchedOs(Protocol):
    """The system calls the decision needs (LinuxSched has them; tests fake them). Each
    setter raises OSError (PermissionError when not permitted)."""

    def set_realtime(self, tid: int, policy: RealtimePolicy, priority: int) -> None: ...
    def set_nice(self, tid: int, nice: int) -> None: ...
    def nice(self, tid: int) -> int: ...
    def rtprio_limit(self) -> int: ...
    def nice_floor(self) -> int: ...
    def set_cpus(self, tid: int, cpus: frozenset[int]) -> None: ...
    def threads(self) -> list[int]: ...


class LinuxSched:
    """The real calls: sched_setscheduler and setpriority on a thread id (Linux: both act on
    one thread, not the whole process)."""

    def set_realtime(self, tid: int, policy: RealtimePolicy, priority: int) -> None:
        if not hasattr(os, "sched_setscheduler"):
            raise OSError("sched_setscheduler is not available on this platform")
        pol = os.SCHED_FIFO if policy == "fifo" else os.SCHED_RR
        os.sched_setscheduler(tid, pol | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))

    def set_nice(self, tid: int, nice: int) -> None:
        os.setpriority(os.PRIO_PROCESS, tid, nice)

    def nice(self, tid: int) -> int:
        return os.getpriority(os.PRIO_PROCESS, tid)

    def rtprio_limit(self) -> int:
        if not hasattr(resource, "RLIMIT_RTPRIO"):
            return 0
        soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        return 99 if soft == resource.RLIM_INFINITY else int(soft)

    def nice_floor(self) -> int:
        """The lowest nice RLIMIT_NICE lets an unprivileged thread take: 20 - the limit."""
        if not hasattr(resource, "RLIMIT_NICE"):
            return 20
        soft = resource.getrlimit(resource.RLIMIT_NICE)[0]
        return -20 if soft == resource.RLIM_INFINITY else 20 - int(soft)

    def set_cpus(self, tid: int, cpus: frozenset[int]) -> None:
        if not hasattr(os, "sched_setaffinity"):
            raise OSError("sched_setaffinity is not available on this platform")
        os.sched_setaffinity(tid, cpus)

    def threads(self) -> list[int]:
        """This process's thread ids (Linux /proc; none elsewhere)."""
        try:
            return [int(t) for t in os.listdir("/proc/self/task")]
        except OSError:
            return []


@dataclass(frozen=True)
class SchedRequest:
    """What the loop asks for (LoopConfig's realtime keys)."""

    mode: RealtimeMode = "auto"
    policy: RealtimePolicy = "fifo"
    priority: int = 10
    fallback_nice: int = -10
    cpus: tuple[int, ...] = ()
    others_nice: int = 0

    @staticmethod
    def of(cfg: LoopConfig) -> SchedRequest:
        return SchedRequest(cfg.realtime, cfg.realtime_policy, cfg.realtime_priority, cfg.fallback_nice, cfg.cpus,
                            cfg.others_nice)


@dataclass(frozen=True)
class SchedOutcome:
    """What the loop's thread got: `got` is the scheduling policy it runs under now."""

    got: Got
    priority: int | None = None   # the real-time priority, when fifo or rr
    nice: int | None = None       # the thread's nice now (None when not read)
    cpus: tuple[int, ...] = ()    # pinned to these, when asked for and permitted
    why: str = ""                 # why it got less than it asked for (empty: all it asked for)
    others_lowered: int = 0       # the process's other threads whose nice was lowered (others_nice)

    @property
    def realtime(self) -> bool:
        return self.got in ("fifo", "rr")


def _err(e: OSError) -> str:
    return e.strerror or str(e)


def claim_cpu(req: SchedRequest, tid: int, sys_: SchedOs) -> SchedOutcome:
    """Real-time scheduling for thread `tid` if permitted (at the priority asked for, or the
    RLIMIT_RTPRIO limit when that is lower), else its nice lowered to `fallback_nice` (or as
    far as RLIMIT_NICE permits), else nothing; raises RealtimeRefused for "required". Then,
    with `others_nice`, the process's other threads lowered to it. "off" touches nothing."""
    if req.mode == "off":
        return SchedOutcome("off")
    got = _claim_thread(req, tid, sys_)
    if req.others_nice >= 0:
        return got
    n, why = lower_others(req.others_nice, tid, sys_)
    return replace(got, others_lowered=n, why=_join(got.why, why))


def _claim_thread(req: SchedRequest, tid: int, sys_: SchedOs) -> SchedOutcome:
    cpus, why_cpus = _pin(req.cpus, tid, sys_)
    if req.mode == "nice":
        return _fallback_nice(req, tid, sys_, cpus, why_cpus)
    try:
        sys_.set_realtime(tid, req.policy, req.priority)
        return SchedOutcome(req.policy, req.priority, None, cpus, why_cpus)
    except OSError as e:
        first = e
    limit = sys_.rtprio_limit()
    if isinstance(first, PermissionError) and 0 < limit < req.priority:
        try:  # an rtprio limit below the priority asked for: the limit's priority
            sys_.set_realtime(tid, req.policy, limit)
            return SchedOutcome(req.policy, limit, None, cpus,
                                _join(f"priority {req.priority} above RLIMIT_RTPRIO {limit}", why_cpus))
        except OSError as e:
            first = e
    why = _join(f"SCHED_{req.policy.upper()} refused: {_err(first)}", why_cpus)
    if req.mode == "required":
        raise RealtimeRefused(why + " (give the daemon CAP_SYS_NICE or an rtprio limit, as the README's "
                                    "'Real-time scheduling' says; or set loop.realtime = \"auto\")")
    return _fallback_nice(req, tid, sys_, cpus, why)


def _fallback_nice(req: SchedRequest, tid: int, sys_: SchedOs, cpus: tuple[int, ...], why: str) -> SchedOutcome:
    """The nice asked for; refused, the lowest RLIMIT_NICE permits (a privileged thread is not
    held to that limit, so it is read only after a refusal)."""
    now = sys_.nice(tid)
    if req.fallback_nice >= now:
        return SchedOutcome("nice", None, now, cpus, why)
    try:
        sys_.set_nice(tid, req.fallback_nice)
        return SchedOutcome("nice", None, req.fallback_nice, cpus, why)
    except OSError as e:
        first = e
    floor = sys_.nice_floor()
    if floor < now:
        try:
            sys_.set_nice(tid, floor)
            return SchedOutcome("nice", None, floor, cpus,
                                _join(why, f"nice {req.fallback_nice} beyond RLIMIT_NICE: {floor}"))
        except OSError as e:
            first = e
    return SchedOutcome("none", None, now, cpus, _join(why, f"nice {req.fallback_nice} refused: {_err(first)}"))


def _pin(cpus: tuple[int, ...], tid: int, sys_: SchedOs) -> tuple[tuple[int, ...], str]:
    if not cpus:
        return (), ""
    try:
        sys_.set_cpus(tid, frozenset(cpus))
        return tuple(sorted(set(cpus))), ""
    except OSError as e:
        return (), f"pinning to CPUs {list(cpus)} refused: {_err(e)}"


def _join(*parts: str) -> str:
    return "; ".join(p for p in parts if p)


def check_required(req: SchedRequest, sys_: SchedOs | None = None) -> None:
    """For loop.realtime = "required": raise RealtimeRefused now (at start-up, before any
    waiting for the vehicle) if real time would be refused; tried on a thread of its own,
    which ends at once."""
    if req.mode != "required":
        return
    refused: list[RealtimeRefused] = []

    def attempt() -> None:
        try:
            claim_cpu(req, threading.get_native_id(), sys_ or LinuxSched())
        except RealtimeRefused as e:
            refused.append(e)

    th = threading.Thread(target=attempt, name="realtime-probe")
    th.start()
    th.join()
    if refused:
        raise refused[0]


def lower_others(nice: int, keep_tid: int, sys_: SchedOs) -> tuple[int, str]:
    """The process's other threads (the link's, zenoh's, the log's) to `nice`, so that one
    holding the interpreter when a tick is due is not kept off the CPU as long; the count
    lowered, and why not all (empty: all)."""
    if nice >= 0:
        return 0, ""
    n, refused = 0, ""
    for tid in sys_.threads():
        if tid == keep_tid:
            continue
        try:
            if sys_.nice(tid) > nice:
                sys_.set_nice(tid, nice)
                n += 1
        except OSError as e:  # a thread that ended meanwhile, or not permitted
            refused = refused or f"others' nice {nice}: {_err(e)}"
    return n, refused
