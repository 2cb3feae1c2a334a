"""The mock over real UDP with a pymavlink client: it must look like PX4 SITL."""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

from tests.mavclient import Client, mavutil
from tools.procs import Child, free_ports, start_child

pytestmark = pytest.mark.loopback
LEVEL_EAST = [0.7071068, 0.0, 0.0, 0.7071068]  # level, PX4 yaw 90 (facing east)


def _start(*extra: str) -> tuple[Child, Client, int]:
    off_local, off_remote, gcs_local, gcs_remote = free_ports(4)
    client = Client(off_remote)
    child = start_child("mock", "mock_vehicle", [
        "--scenario", "scenarios/short.toml", "--offboard-local-port", str(off_local),
        "--offboard-remote-port", str(off_remote), "--gcs-local-port", str(gcs_local),
        "--gcs-remote-port", str(gcs_remote), *extra])
    return child, client, off_local


@pytest.fixture
def mock() -> Iterator[tuple[Child, Client, int]]:
    child, client, port = _start()
    try:
        yield child, client, port
    finally:
        client.close()
        child.stop()


def _stream(client: Client, seconds: float, thrust: float = 0.1, hz: float = 20.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        client.setpoint(LEVEL_EAST, thrust)
        time.sleep(1.0 / hz)
        client.drain()


def test_ready_line_names_ports(mock: tuple[Child, Client, int]) -> None:
    child, _, port = mock
    assert child.ready["program"] == "mock-vehicle"
    assert int(child.ready["offboard_local"]) == port and child.ready["sysid"] == "1"


def test_heartbeat_as_px4_quadrotor(mock: tuple[Child, Client, int]) -> None:
    _, client, _ = mock
    hb = client.recv("HEARTBEAT")
    assert hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == 3 << 16  # POSCTL
    assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavutil.mavlink.MAV_STATE_STANDBY
    # telemetry at PX4's onboard rates
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 1.0:
        client.recv("LOCAL_POSITION_NED")
        n += 1
    assert 24 <= n <= 36


def test_offboard_gate_is_on_arming(mock: tuple[Child, Client, int]) -> None:
    _, client, _ = mock
    client.heartbeat()
    assert client.command(176, 1, 6, 0) == 0       # PX4 main: ACK 0 and entered without a stream ...
    assert client.wait_mode(6, timeout=2.0)
    assert client.command(400, 1) == 1              # ... arming without a live stream is refused
    _stream(client, 0.1)
    # arm, climb, then the in-flight disarm is refused and a forced one accepted
    assert client.command(400, 1) == 0
    _stream(client, 2.0, thrust=0.7)
    assert client.command(400, 0) == 1
    assert client.command(400, 0, 21196) == 0


def test_legacy_reject_flag() -> None:
    child, client, _ = _start("--legacy-offboard-reject")
    try:
        client.heartbeat()
        assert client.command(176, 1, 6, 0) == 1
    finally:
        client.close()
        child.stop()


def test_commands_and_params(mock: tuple[Child, Client, int]) -> None:
    _, client, _ = mock
    client.heartbeat()
    assert client.command(31010) == 3  # unknown: UNSUPPORTED
    assert client.command(400, 1) == 0 and client.command(400, 0) == 0
    client.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    pv = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "MPC_THR_HOVER")
    assert pv.param_value == pytest.approx(1.5 * 9.80665 / 28.0, rel=1e-5)
    client.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    pv = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert pv.param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 0
    client.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 0.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    pv = client.recv("PARAM_VALUE", cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    assert pv.param_value == pytest.approx(0.5)
    client.mav.param_request_list_send(1, 1)
    names = set()
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline:
        pv = client.recv("PARAM_VALUE")
        names.add(pv.param_id)
        if len(names) >= pv.param_count:
            break
    assert {"MPC_THR_HOVER", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DISARM_LAND"} <= names
    # message interval and AUTOPILOT_VERSION
    assert client.command(511, 32, 10000) == 0
    time.sleep(0.3)
    client.drain()
    n, t0 = 0, time.monotonic()
    while time.monotonic() - t0 < 1.0:
        client.recv("LOCAL_POSITION_NED")
        n += 1
    assert 85 <= n <= 115
    assert client.command(512, 148) == 0
    av = client.recv("AUTOPILOT_VERSION")
    assert av.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET


def test_offboard_loss_at_com_of_loss_t(mock: tuple[Child, Client, int]) -> None:
    child, client, _ = mock
    client.heartbeat()
    _stream(client, 1.3)
    assert client.command(176, 1, 6, 0) == 0 and client.wait_mode(6)
    assert client.command(400, 1) == 0
    _stream(client, 1.5, thrust=0.6)
    # stop the stream: PX4 leaves OFFBOARD after COM_OF_LOSS_T, to Position (COM_OBL_RC_ACT 0)
    assert client.wait_mode(3, timeout=3.0)
    fs = child.wait_event("mock.failsafe", 2.0)
    assert fs["what"] == "offboard lost" and 1.0 <= fs["gap_s"] <= 1.0 + 2.0 / 250.0
    st = client.recv("STATUSTEXT", cond=lambda m: "failsafe" in m.text)
    assert st.severity == mavutil.mavlink.MAV_SEVERITY_CRITICAL


def test_locks_onto_its_peer_and_survives_garbage(mock: tuple[Child, Client, int]) -> None:
    child, client, port = mock
    client.heartbeat()
    client.recv("HEARTBEAT")
    # a second process talking to the link gets nothing back
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind(("127.0.0.1", 0))
    intruder.settimeout(0.5)
    mav2 = mavutil.mavlink.MAVLink(None, 254, 1)
    intruder.sendto(mav2.heartbeat_encode(18, 8, 0, 0, 0).pack(mav2), ("127.0.0.1", port))
    with pytest.raises(socket.timeout):
        intruder.recvfrom(4096)
    # a flood of random bytes from the peer's own address is ignored
    rng = np.random.default_rng(5)
    sock = client.conn.port
    for i in range(200):  # valid MAVLink for another system: ignored and counted
        client.mav.command_long_send(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        if i % 20 == 0:
            time.sleep(0.01)
    for i in range(3000):  # paced so the count is the mock's, not the kernel's drops
        if i % 100 == 0:
            client.drain()
            time.sleep(0.02)
        sock.sendto(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes(), ("127.0.0.1", port))
    client.drain()
    assert client.command(400, 1, timeout=10.0) == 0  # still answering
    code = child.stop()
    assert code == 0
    (ex,) = child.events("mock.exit")
    link = ex["links"]["offboard"]
    assert link["bad_data"] > 1000 and link["other_peer"] >= 1 and link["other_system"] == 200
    assert ex["sim_t"] > 1.0 and ex["failsafes"] == 0


def test_sigterm_exits_cleanly(mock: tuple[Child, Client, int]) -> None:
    # at once after READY: the handlers are in place before it is printed
    child, _, _ = mock
    assert child.stop() == 0
    (ex,) = child.events("mock.exit")
    assert ex["failsafes"] == 0 and not ex["armed"] and ex["mode"] == "POSCTL"
