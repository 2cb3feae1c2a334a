"""A PX4 client sees the mock as PX4: MAVSDK (4.x) connects, shows its mode, arms it, starts offboard."""

from __future__ import annotations

import time

import mavsdk  # a declared test dependency (pyproject [test]): missing means failing, never skipping
import pytest

from tools.procs import free_ports, start_child

pytestmark = pytest.mark.loopback


def test_mavsdk_connects_arms_and_starts_offboard() -> None:
    from mavsdk.plugins import action, offboard, telemetry

    a, b, c, d = free_ports(4)
    mock = start_child("mock", "mock_vehicle", [
        "--scenario", "scenarios/short.toml", "--offboard-local-port", str(a), "--offboard-remote-port", str(b),
        "--gcs-local-port", str(c), "--gcs-remote-port", str(d)])
    m = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert int(m.add_any_connection(f"udpin://127.0.0.1:{b}")) == 0
        system = m.first_autopilot(10.0)
        assert system is not None and system.get_system_id() == 1 and system.has_autopilot()
        tel, act, off = telemetry.Telemetry(system), action.Action(system), offboard.Offboard(system)
        time.sleep(1.0)
        assert tel.flight_mode().name == "POSCTL" and not tel.armed()
        # MAVSDK's documented flow: one setpoint, start() once, arm (PX4 main enters OFFBOARD at
        # once and gates arming on the stream that start() runs)
        off.set_attitude(offboard.Attitude(0.0, 0.0, 90.0, 0.1))
        off.start()
        deadline = time.monotonic() + 3.0
        while tel.flight_mode().name != "OFFBOARD" and time.monotonic() < deadline:
            time.sleep(0.1)
        assert tel.flight_mode().name == "OFFBOARD"
        act.arm()
        off.set_attitude(offboard.Attitude(0.0, 0.0, 90.0, 0.7))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and -tel.position_velocity_ned().position.down_m < 1.0:
            time.sleep(0.1)
        assert -tel.position_velocity_ned().position.down_m >= 1.0
        deadline = time.monotonic() + 2.0  # armed shows in the next 1 Hz HEARTBEAT
        while not tel.armed() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert tel.armed()
        off.stop()
    finally:
        m.destroy()
        code = mock.stop()
    assert code == 0
    assert [e["why"] for e in mock.events("mock.mode") if e["new"] == "OFFBOARD"] == ["commanded"]
    assert len(mock.events("mock.armed")) == 1
