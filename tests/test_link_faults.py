"""Faults on the MAVLink link (tools.udp_relay between the mock and the daemon) and CPU
starvation of the daemon, in real loopback flights of the short scenario. CI runs one of each
kind; the whole set runs with `pytest -m long`."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from tests.flight import LoopbackFlight

pytestmark = pytest.mark.loopback
PROOF_OF_LIFE_S = 0.5   # PX4: setpoints further apart than this are no stream (px4-offboard-facts.md)


def _when_flying(f: LoopbackFlight, timeout_s: float = 30.0, height_m: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            z = f.truth()["z_enu_m"]
            if len(z) and z[-1] > height_m:
                return
        except (OSError, ValueError, KeyError):
            pass
        assert time.monotonic() < deadline, "not flying"
        time.sleep(0.1)


def _mock_exit(f: LoopbackFlight) -> dict[str, object]:
    assert f.mock is not None
    evs = f.mock.events("mock.exit")
    assert evs, f.mock.output()[-1500:]
    return dict(evs[-1].fields)


def _gap_flight(tmp_path: Path, gap_s: float) -> tuple[LoopbackFlight, int]:
    f = LoopbackFlight(tmp_path, relay_args=["--signal-gap", str(gap_s)])
    with f:
        _when_flying(f)
        assert f.relay is not None
        os.kill(f.relay.proc.pid, signal.SIGUSR1)
        f.relay.wait_event("relay.gap", 5.0)
        code = f.wait_daemon_exit(90.0)
    return f, code


def test_telemetry_gap_half_a_second_pauses_and_resumes(tmp_path: Path) -> None:
    """0.5 s without telemetry mid-flight: the state goes stale (0.3 s), the daemon holds a
    level hover and resumes when telemetry returns; the stream never stops, the vehicle stays
    in OFFBOARD and reaches the goal."""
    f, code = _gap_flight(tmp_path, 0.5)
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    d = f.daemon
    assert d is not None and len(d.events("telemetry_stale")) == 1 and not d.events("left_offboard")
    assert not d.events("stopped_commanding")
    m = _mock_exit(f)
    assert m["failsafes"] == 0 and float(m["max_setpoint_gap_s"]) < PROOF_OF_LIFE_S, m  # type: ignore[arg-type]
    s = f.score()
    assert s.goal_reached and s.collisions == 0, s


@pytest.mark.long
def test_telemetry_gap_a_tenth_of_a_second_has_no_visible_effect(tmp_path: Path) -> None:
    f, code = _gap_flight(tmp_path, 0.1)
    assert code == 0
    d = f.daemon
    assert d is not None and not d.events("telemetry_stale") and not d.events("left_offboard")
    assert _mock_exit(f)["failsafes"] == 0
    s = f.score()
    assert s.goal_reached and s.collisions == 0, s


@pytest.mark.long
def test_telemetry_gap_two_seconds_the_failsafe_takes_over(tmp_path: Path) -> None:
    """2 s: the daemon stops commanding after its hover, PX4's offboard-loss failsafe takes
    the vehicle, and when telemetry returns the daemon does not take it back (exit 3)."""
    f, code = _gap_flight(tmp_path, 2.0)
    d = f.daemon
    assert d is not None and code == 3, d.output()[-2000:]
    assert len(d.events("telemetry_stale")) == 1 and d.events("stopped_commanding")
    assert int(_mock_exit(f)["failsafes"]) == 1  # type: ignore[call-overload]
    tr = f.truth()
    assert float(np.min(tr["z_enu_m"][tr["t_unix_s"] > tr["t_unix_s"][0] + 10])) > 1.0  # never fell


def _faulty_flight(tmp_path: Path, args: list[str]) -> tuple[LoopbackFlight, int]:
    f = LoopbackFlight(tmp_path, relay_args=args)
    with f:
        code = f.wait_daemon_exit(120.0)
    return f, code


def test_twenty_percent_loss_with_duplicates_and_reordering(tmp_path: Path) -> None:
    """20 % of datagrams lost both ways, 5 % duplicated, 5 % overtaken: no collision, and
    no fight with the failsafe (the flight reaches the goal with none, or the daemon leaves
    it to the vehicle)."""
    f, code = _faulty_flight(tmp_path, ["--loss", "0.2", "--dup", "0.05", "--reorder", "0.05"])
    assert f.relay is not None
    relay = f.relay.events("relay.exit")[-1]
    assert int(relay["dropped"]) > 500 and int(relay["dup"]) > 100 and int(relay["reordered"]) > 100, relay
    s = f.score()
    assert s.collisions == 0, s
    m = _mock_exit(f)
    if code == 0:
        assert s.goal_reached and m["failsafes"] == 0, (s, m)
    else:
        assert code == 3 and int(m["failsafes"]) >= 1, f.daemon.output()[-2000:]  # type: ignore[union-attr,call-overload]


@pytest.mark.long
def test_five_percent_loss_reaches_the_goal(tmp_path: Path) -> None:
    f, code = _faulty_flight(tmp_path, ["--loss", "0.05"])
    s = f.score()
    assert code == 0 and s.goal_reached and s.collisions == 0, s
    assert _mock_exit(f)["failsafes"] == 0


def test_cpu_starvation_of_the_daemon(tmp_path: Path) -> None:
    """The daemon stopped (SIGSTOP) for 0.2 s every second of the flight: its overruns are
    counted, the setpoint stream never pauses past PX4's proof-of-life limit, goal reached."""
    f = LoopbackFlight(tmp_path)
    with f:
        _when_flying(f)
        assert f.daemon is not None
        pid = f.daemon.proc.pid
        stops = 0
        while f.daemon.proc.poll() is None and stops < 10:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.2)
            os.kill(pid, signal.SIGCONT)
            stops += 1
            time.sleep(0.8)
        code = f.wait_daemon_exit(90.0)
    assert stops >= 5 and code == 0, f.daemon.output()[-2000:]
    summary = f.summary()
    assert summary is not None and summary["tick_overruns"] >= stops, summary
    m = _mock_exit(f)
    assert m["failsafes"] == 0 and float(m["max_setpoint_gap_s"]) < PROOF_OF_LIFE_S, m  # type: ignore[arg-type]
    s = f.score()
    assert s.goal_reached and s.collisions == 0, s


def test_ten_thousand_new_ids_mid_flight_do_not_take_the_flight(tmp_path: Path) -> None:
    """Issue 13's first finding, in a real flight: a second Zenoh client publishes 10,000
    detections with distinct new ids (plausible ones, inside the world, off the path) as fast
    as it can while the vehicle flies. The tracks stay capped, the stream never pauses past
    proof of life, no failsafe, the goal is reached without collision."""
    import zenoh

    from smpc_offboard.contracts import wire
    from smpc_offboard.contracts.types import Detection
    from smpc_offboard.io.zenoh_feed import make_config

    f = LoopbackFlight(tmp_path)
    with f:
        _when_flying(f)
        s = zenoh.open(make_config("client", connect=[f.endpoint], connect_timeout_s=5.0))
        try:
            t0 = time.monotonic()
            for i in range(10_000):
                d = Detection(f"flood{i}", time.time(), [float(i % 60) - 15.0, 15.0 + (i % 5) * 0.5], 1.0)
                # BLOCK: the test needs every payload delivered (zenoh's default drops under
                # congestion, and a session closed at once drops what is still queued: a CI run
                # delivered 3,549 of 10,000), so the session stays open until the flight ends
                s.put(f"smpc/obstacles/flood{i}/detection", wire.encode_detection(d),
                      congestion_control=zenoh.CongestionControl.BLOCK)
            flood_s = time.monotonic() - t0
            code = f.wait_daemon_exit(90.0)
        finally:
            s.close()
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    summary = f.summary()
    assert summary is not None
    feed = summary["feed"]
    assert feed["received"] >= 10_000 and feed["tracks"] <= 64 + 1 and feed["evicted"] >= 9_000, (flood_s, feed)
    m = _mock_exit(f)
    assert m["failsafes"] == 0 and float(m["max_setpoint_gap_s"]) < PROOF_OF_LIFE_S, m  # type: ignore[arg-type]
    sc = f.score()
    assert sc.goal_reached and sc.collisions == 0, sc
    print(f"flood of 10,000 ids in {flood_s:.2f} s: tick p99 {summary['tick_ms_p99']} ms, "
          f"overruns {summary['tick_overruns']}, longest setpoint gap {m['max_setpoint_gap_s']} s")
