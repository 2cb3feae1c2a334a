"""tools.bench_load's pieces: the load it starts and stops by pid, the figures it reads from
the demo's echo of the daemon, and its medians."""

from __future__ import annotations

import os
import time

import pytest

from tools.bench_load import FlightFigures, cpu_load, daemon_events, medians


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        rest = fh.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.loopback  # child processes: with the others (conftest)
def test_the_load_is_k_busy_processes_killed_by_pid_after() -> None:
    with cpu_load(2) as pids:
        assert len(set(pids)) == 2
        deadline = time.monotonic() + 30.0
        while min(_cpu_s(p) for p in pids) < 0.2:  # each one burns CPU
            assert time.monotonic() < deadline, "the busy loops did not run"
            time.sleep(0.05)
    for p in pids:
        assert not os.path.exists(f"/proc/{p}"), p  # killed and reaped


def test_the_daemons_events_are_read_from_the_demos_echo() -> None:
    err = "\n".join([
        '[mock-vehicle] EVENT {"kind":"summary","t":1,"ticks":1}',
        '[smpc-offboard] 2026 smpc-offboard INFO summary: ...',
        '[smpc-offboard] EVENT {"kind":"loop_sched","t":2,"severity":"info","policy":"fifo","detail":"x"}',
        '[smpc-offboard] EVENT {"kind":"summary","t":3,"tick_ms_p50":2.1,"tick_ms_p99":3.5}',
    ])
    assert daemon_events(err, "summary") == [{"tick_ms_p50": 2.1, "tick_ms_p99": 3.5}]
    assert daemon_events(err, "loop_sched")[0]["policy"] == "fifo"


def _f(label: str, loaded: bool, p99: float | None, over: int | None, goal: bool = True) -> FlightFigures:
    return FlightFigures(label, loaded, 0, 2.0, p99, None, over, 0 if p99 is not None else None, goal,
                         0 if goal else None, "fifo", 1.0)


def test_medians_per_code_and_condition_leave_out_flights_without_figures() -> None:
    med = medians([_f("a", False, 3.0, 1), _f("a", False, 5.0, 3), _f("a", False, 4.0, 2),
                   _f("a", True, 9.0, 7), _f("a", True, None, None, goal=False), _f("b", True, 20.0, 50)])
    assert med["a quiet"]["tick_ms_p99"] == 4.0 and med["a quiet"]["tick_overruns"] == 2
    assert med["a quiet"]["goals"] == "3/3" and med["a quiet"]["max_tick_ms_p99"] == 5.0
    assert med["a loaded"]["tick_ms_p99"] == 9.0 and med["a loaded"]["goals"] == "1/2"
    assert med["b loaded"]["tick_overruns"] == 50 and set(med) == {"a quiet", "a loaded", "b loaded"}
