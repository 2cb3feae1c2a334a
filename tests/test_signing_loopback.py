"""MAVLink 2 signing between the daemon and the mock, over real UDP: a process without the
key can neither arm, disarm, switch mode nor steer the signed vehicle, nor feed the signed
daemon telemetry, while the signed daemon flies it to the goal."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from tests.flight import LoopbackFlight  # noqa: E402

pytestmark = pytest.mark.loopback


def _unsigned_attacks(mock_port: int, daemon_port: int, seconds: float) -> int:
    """Unsigned commands and setpoints at the mock, fake autopilot telemetry at the daemon;
    the attacker first tries to take the vehicle's own port (it cannot: no SO_REUSEADDR)."""
    thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    thief.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    with pytest.raises(OSError):
        thief.bind(("127.0.0.1", mock_port))
    thief.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = mavlink.MAVLink(None, 1, 191)   # the daemon's own ids, without the key
    fake = mavlink.MAVLink(None, 1, 1)    # the vehicle's ids
    n = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for m in (mav.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),          # force disarm
                  mav.command_long_encode(1, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0),              # POSCTL
                  mav.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.0)):  # thrust 0
            sock.sendto(m.pack(mav), ("127.0.0.1", mock_port))
        for m in (fake.heartbeat_encode(2, 12, 0x81, 6 << 16, 4),
                  fake.local_position_ned_encode(0, 0.0, 0.0, -50.0, 0.0, 0.0, 0.0)):
            sock.sendto(m.pack(fake), ("127.0.0.1", daemon_port))
        n += 5
        time.sleep(0.01)
    sock.close()
    return n


def test_signed_daemon_flies_a_signed_vehicle_that_ignores_the_unsigned(tmp_path: Path) -> None:
    key = tmp_path / "mavlink.key"
    key.write_text(bytes(range(32)).hex() + "\n")
    with LoopbackFlight(tmp_path, mock_args=["--signing-key", str(key)], daemon_args=["--signing-key", str(key)]) as f:
        assert f.mock is not None and f.daemon is not None
        assert f.mock.ready["signing"] == "on" and f.daemon.ready["signing"] == "on"
        f.mock.wait_event("mock.armed", 15.0)
        deadline = time.monotonic() + 20.0
        while not (len(tr := f.truth()["z_enu_m"]) and tr[-1] > 3.0):
            assert time.monotonic() < deadline, "not climbing"
            time.sleep(0.2)
        sent = _unsigned_attacks(f.ports.off_local, f.ports.off_remote, 2.0)
        code = f.wait_daemon_exit(90.0)
        f.stop()
        ex = f.mock.events("mock.exit")
    assert code == 0, f.daemon.output()[-2000:]
    s = f.score()
    assert s.goal_reached
    # not one unsigned command was taken: armed all along, never out of OFFBOARD before the landing
    modes = [(e["old"], e["new"], e["why"]) for e in f.mock.events("mock.mode")]
    assert ("OFFBOARD", "POSCTL", "commanded") not in modes
    assert [e["why"] for e in f.mock.events("mock.disarmed")] in ([], ["auto-disarm after landing"])
    # and they were counted: the offboard link's bad frames (failed signatures) at least those sent
    off = ex[0]["links"]["offboard"]
    assert len(ex) == 1 and off["bad_data"] + off["other_peer"] >= 0.9 * sent * 3 / 5   # each one counted
    assert ex[0]["signing"]["offboard"]["good"] > 500                                   # the daemon's, signed
    tr = f.truth()
    assert float(np.max(tr["z_enu_m"])) < 15.0  # the fake "z = 50" never reached the daemon's state
    summary = f.summary()
    assert summary is not None and summary["goal_reached"]
    link = summary["link"]
    assert link["transport"].get("other_peer", 0) + link["transport"].get("bad_data", 0) >= 0.9 * sent * 2 / 5
    assert link["signing"]["good"] > 1000 and link["signing"]["bad_signature"] == 0


def test_a_bad_key_file_is_a_config_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.key"
    bad.write_text("not-a-key\n")
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "smpc_offboard", "run", "--scenario", "scenarios/short.toml",
                           "--no-zenoh", "--signing-key", str(bad), "--connection", "udpin:127.0.0.1:0",
                           "--log", str(tmp_path / "x.mcap")], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "64 hex characters" in proc.stderr


def test_unsigned_a_lone_heartbeat_from_another_port_cannot_take_the_link(tmp_path: Path) -> None:
    """Without signing: another local port floods autopilot HEARTBEATs (the vehicle's own
    system id, 50 Hz) from before the daemon starts. The daemon locks onto the address that
    sends both HEARTBEAT and LOCAL_POSITION_NED (the mock), says another autopilot is there,
    and flies to the goal."""
    import threading

    stop = threading.Event()

    def rogue(port: int) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fake = mavlink.MAVLink(None, 1, 1)
        while not stop.is_set():
            sock.sendto(fake.heartbeat_encode(2, 12, 0x81, 6 << 16, 4).pack(fake), ("127.0.0.1", port))
            time.sleep(0.02)
        sock.close()

    f = LoopbackFlight(tmp_path, start_daemon=False, start_publisher=False)
    with f:
        th = threading.Thread(target=rogue, args=(f.off_remote,), daemon=True)
        th.start()
        try:
            f.start_the_daemon()
            f.start_the_publisher()
            code = f.wait_daemon_exit(90.0)
        finally:
            stop.set()
            th.join(2.0)
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    summary = f.summary()
    assert summary is not None and summary["link"]["other_autopilots"] >= 1
    assert "another autopilot heard" in f.daemon.output()  # type: ignore[union-attr]
    s = f.score()
    assert s.goal_reached and s.collisions == 0, s
