"""The daemon against the mock over real MAVLink/UDP and Zenoh: real processes, free ports."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from smpc_offboard.contracts import events
from smpc_offboard.io.flightlog import read_log
from smpc_offboard.io.plots import plot_log
from smpc_offboard.io.zenoh_feed import make_config
from tests.flight import LoopbackFlight
from tests.mavclient import Client
from tools.procs import REPO_ROOT

pytestmark = pytest.mark.loopback


def _wait_truth(f: LoopbackFlight, cond: object, timeout_s: float) -> dict[str, np.ndarray]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.3)
        try:
            tr = f.truth()
        except (OSError, ValueError, KeyError):
            continue
        if len(tr["t_unix_s"]) and cond(tr):  # type: ignore[operator]
            return tr
    raise TimeoutError("truth condition not met")


def test_handshake_then_flight_through_obstacles(tmp_path: Path) -> None:
    """(1) armed in OFFBOARD within 10 s of start; (2) reaches the goal, no collision."""
    with LoopbackFlight(tmp_path) as f:
        t_offboard = f.mock_event_time("mock.mode", 10.0, lambda e: e["new"] == "OFFBOARD")
        t_armed = f.mock_event_time("mock.armed", 10.0)
        assert t_offboard <= t_armed <= 10.0
        code = f.wait_daemon_exit(90.0)
        assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    s = f.score()
    assert s.goal_reached and s.collisions == 0 and s.min_clearance_m > 0.0, s
    assert s.flight_time_s is not None and s.flight_time_s < 30.0
    summary = f.summary()
    assert summary is not None and summary["goal_reached"] and summary["feed"]["rejected"] == {}
    assert summary["exit_code"] == 0 and summary["setpoints_sent"] > 500
    # the ledger of expected collision steps (the default budget: 0.01 for the one obstacle), in
    # the summary and in the ticks' records: monotone, of the budget's order (nought when the guide passes wide)
    assert 0.0 <= summary["risk_spent"] <= 0.03, summary["risk_spent"]
    recs = list(read_log(f.log))
    assert len(recs) > 200 and any("diag" in r for r in recs)
    spent = [r["diag"]["risk_spent"] for r in recs if "diag" in r]
    assert spent[-1] == pytest.approx(summary["risk_spent"], abs=1e-5) and all(np.diff(spent) >= 0)
    files = plot_log(f.log, tmp_path / "plots")
    assert [p.name for p in files] == ["path_2d.png", "path_3d.png", "distance.png", "solve_time.png"]
    assert all(p.stat().st_size > 10_000 for p in files)


def test_daemon_killed_mid_flight_mock_holds(tmp_path: Path) -> None:
    """(3) the daemon killed: the mock leaves OFFBOARD at COM_OF_LOSS_T and holds."""
    with LoopbackFlight(tmp_path) as f:
        _wait_truth(f, lambda tr: tr["z_enu_m"][-1] > 3.0, 30.0)
        f.daemon.send_signal(signal.SIGKILL)  # type: ignore[union-attr]
        fs = f.mock.wait_event("mock.failsafe", 5.0)  # type: ignore[union-attr]
        assert fs["what"] == "offboard lost" and 1.0 <= fs["gap_s"] <= 1.0 + 2 / 250
        f.mock.wait_event("mock.mode", 2.0, lambda e: e["old"] == "OFFBOARD" and e["new"] == "POSCTL")  # type: ignore[union-attr]
        # Until the switch the vehicle flew the last setpoint for COM_OF_LOSS_T (as PX4
        # does): killed while braking the climb, that is a second of low thrust and a drop
        # of up to ~2.5 m that the hold then catches. It settles within seconds.
        t_switch = time.time()

        def settled(tr: dict[str, np.ndarray]) -> bool:
            tail = tr["t_unix_s"] > tr["t_unix_s"][-1] - 1.5
            return bool(tr["t_unix_s"][-1] > t_switch + 2.0 and np.all(tr["z_enu_m"][tail] > 2.0)
                        and float(np.max(np.abs(tr["vz_enu_m_s"][tail]))) < 0.3)

        tr = _wait_truth(f, settled, 10.0)  # holding, not falling
    assert float(np.min(tr["z_enu_m"][tr["t_unix_s"] > t_switch])) > 0.5
    # the log of a killed daemon still reads (up to its last chunk) and plots
    recs = list(read_log(f.log))
    assert len(recs) > 100 and any("diag" in r for r in recs)
    assert len(plot_log(f.log, tmp_path / "plots")) == 4


def test_sensor_outage_vehicle_slows_and_stops(tmp_path: Path) -> None:
    """(4) the obstacle sensor goes silent mid-flight: the vehicle slows below 0.5 m/s."""
    with LoopbackFlight(tmp_path, publisher_args=["--outage", "6:40"]) as f:
        silent = f.daemon.wait_event("feed_silent", 20.0)  # type: ignore[union-attr]
        t_stop = silent.t + 1.5 + 1.5  # the stop ramp, then settled
        tr = _wait_truth(f, lambda tr: tr["t_unix_s"][-1] > t_stop + 1.5, 20.0)
        f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        code = f.wait_daemon_exit(20.0)
    window = tr["t_unix_s"] > t_stop
    speed = np.linalg.norm(np.stack([tr["vx_enu_m_s"], tr["vy_enu_m_s"]], 1), axis=1)
    assert window.sum() > 20
    assert float(np.max(speed[window])) < 0.5, float(np.max(speed[window]))
    assert float(np.max(tr["x_enu_m"][window])) < 15.0 - 2.0  # stopped short of the unseen obstacle
    assert f.score().collisions == 0
    assert code == 0


def test_sigterm_switches_to_hold_and_exits_zero(tmp_path: Path) -> None:
    """(5) SIGTERM mid-flight: vehicle in Hold, daemon exit code 0."""
    with LoopbackFlight(tmp_path) as f:
        _wait_truth(f, lambda tr: tr["x_enu_m"][-1] > 3.0, 30.0)
        f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        code = f.wait_daemon_exit(15.0)
        f.mock.wait_event("mock.mode", 1.0, lambda e: e["new"] == "AUTO.LOITER" and e["why"] == "commanded")  # type: ignore[union-attr]
        tr = _wait_truth(f, lambda tr: tr["mode"][-1] == "AUTO.LOITER", 5.0)
        assert f.mock.events("mock.failsafe") == []  # type: ignore[union-attr]
    assert code == 0
    assert tr["armed"][-1] == 1


def test_refused_mode_switch_is_reported(tmp_path: Path) -> None:
    """(6) the vehicle refuses OFFBOARD: the daemon says so and never arms it."""
    with LoopbackFlight(tmp_path, mock_args=["--refuse-mode", "OFFBOARD"]) as f:
        code = f.wait_daemon_exit(30.0)
    assert code == 3
    ended = f.daemon.events("ended")  # type: ignore[union-attr]
    assert ended and "mode switch refused: OFFBOARD not entered" in ended[-1]["reason"]
    tries = f.daemon.events("mode_not_entered")  # type: ignore[union-attr]
    assert [(e["mode"], e["attempt"], e["ack"]) for e in tries] == [("OFFBOARD", i, "DENIED") for i in (1, 2, 3)]
    assert f.mock.events("mock.armed") == []  # type: ignore[union-attr]


def _shifted_short(tmp_path: Path, anchor: bool = True) -> Path:
    """The short scenario moved to start at world (20, 10, 0); with or without its anchor."""
    src = (Path(__file__).resolve().parents[1] / "scenarios/short.toml").read_text()
    shifted = (src.replace("start_enu_m = [0.0, 0.0, 0.0]", "start_enu_m = [20.0, 10.0, 0.0]")
               .replace("[[0.0, 0.0, 5.0], [30.0, 0.0, 5.0]]", "[[20.0, 10.0, 5.0], [50.0, 10.0, 5.0]]")
               .replace("center_enu_m = [15.0, 0.3]", "center_enu_m = [35.0, 10.3]")
               .replace("bounds_min_enu_m = [-20.0, -20.0, 0.0]", "bounds_min_enu_m = [0.0, -10.0, 0.0]")
               .replace("bounds_max_enu_m = [50.0, 20.0, 20.0]", "bounds_max_enu_m = [70.0, 30.0, 20.0]"))
    if not anchor:
        shifted = re.sub(r"^world_origin_lla = .*$", "", shifted, flags=re.M)
    scen = tmp_path / ("shifted.toml" if anchor else "shifted-no-anchor.toml")
    scen.write_text(shifted)
    return scen


def test_gps_places_a_vehicle_whose_origin_is_where_it_booted(tmp_path: Path) -> None:
    """(7) PX4-like local origin at the start position and no --local-origin: the daemon asks
    for GPS_GLOBAL_ORIGIN, places the vehicle at world (20, 10, 0) and flies the world path."""
    scen = _shifted_short(tmp_path)
    with LoopbackFlight(tmp_path, scenario=str(scen), mock_args=["--origin-at-start"]) as f:
        code = f.wait_daemon_exit(90.0)
    assert code == 0
    placed = f.daemon.events("placed")  # type: ignore[union-attr]
    assert len(placed) == 1 and placed[0]["source"] == "GPS_GLOBAL_ORIGIN", f.daemon.output()[-2000:]  # type: ignore[union-attr]
    np.testing.assert_allclose([placed[0]["x"], placed[0]["y"], placed[0]["z"]], [20.0, 10.0, 0.0], atol=0.02)
    s = f.score()
    # placement is under test here; grazing the obstacle is the chance constraint's (issue 12)
    assert s.goal_reached and s.min_clearance_m > -0.5
    tr = f.truth()
    # it took off where the world says it stands, and ends at the world goal (in between, the
    # guide's way round the obstacle)
    up = np.flatnonzero(tr["z_enu_m"] > 1.0)
    assert len(up) and float(np.hypot(tr["x_enu_m"][up[0]] - 20.0, tr["y_enu_m"][up[0]] - 10.0)) < 0.5
    assert abs(float(tr["x_enu_m"][-1]) - 50.0) < 1.0 and abs(float(tr["y_enu_m"][-1]) - 10.0) < 0.5


def test_without_an_anchor_the_local_origin_places_it(tmp_path: Path) -> None:
    """No geodetic anchor: --local-origin (typed as the README shows it) places the vehicle."""
    scen = _shifted_short(tmp_path, anchor=False)
    with LoopbackFlight(tmp_path, scenario=str(scen), mock_args=["--origin-at-start"],
                daemon_args=["--local-origin", "20,10,0"]) as f:
        placed = f.daemon.wait_event("placed", 20.0)  # type: ignore[union-attr]
        f.daemon.wait_event("phase", 30.0, lambda e: e["new"] == "flying")  # type: ignore[union-attr]
        tr = _wait_truth(f, lambda tr: tr["z_enu_m"][-1] > 2.0, 20.0)
        f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        code = f.wait_daemon_exit(15.0)
    assert code == 0
    assert placed["source"] == "local_origin_enu_m" and (placed["x"], placed["y"], placed["z"]) == (20.0, 10.0, 0.0)
    assert abs(float(tr["x_enu_m"][-1]) - 20.0) < 2.0 and abs(float(tr["y_enu_m"][-1]) - 10.0) < 1.0


def test_no_world_position_refuses_to_arm(tmp_path: Path) -> None:
    """Neither an anchor nor --local-origin: pre-arm refusal, exit 2 before READY (nothing is
    touched), and the vehicle never armed."""
    scen = _shifted_short(tmp_path, anchor=False)
    with LoopbackFlight(tmp_path, scenario=str(scen), mock_args=["--origin-at-start"], start_daemon=False,
                start_publisher=False) as f:
        proc = subprocess.run(
            [sys.executable, "-m", "smpc_offboard", "run", "--scenario", str(scen), "--no-zenoh",
             "--connection", f"udpin:127.0.0.1:{f.off_remote}", "--log", str(f.log)],
            cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=60)
        tr = f.truth()
    assert proc.returncode == 2, proc.stdout[-2000:]
    ended = events.last(proc.stdout, "ended")
    assert ended is not None and ended["code"] == 2
    assert "pre-arm: REFUSED: cannot place the vehicle in the world" in ended["reason"]
    assert "REFUSED: cannot place the vehicle" in proc.stderr  # and people are told
    assert tr["armed"].max() == 0


def test_shadow_sends_nothing(tmp_path: Path) -> None:
    """(8) --shadow: the mock receives no SET_ATTITUDE_TARGET and no command."""
    with LoopbackFlight(tmp_path, daemon_args=["--shadow"]) as f:
        sess = zenoh.open(make_config("client", connect=[f.endpoint], connect_timeout_s=5.0))
        states: list[bytes] = []
        sub = sess.declare_subscriber("smpc/vehicles/1/state", lambda s: states.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 20.0
        while len(states) < 30:  # 3 s of the 10 Hz state, published while computing
            assert time.monotonic() < deadline, f"{len(states)} states in 20 s"
            time.sleep(0.1)
        f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
        code = f.wait_daemon_exit(10.0)
        sub.undeclare()
        sess.close()
        f.kids.stop_all()
    assert code == 0
    ex = f.mock.events("mock.exit")  # type: ignore[union-attr]
    assert len(ex) == 1 and ex[0]["setpoints"] == 0
    by_type = ex[0]["by_type"]["offboard"]
    assert "SET_ATTITUDE_TARGET" not in by_type and "COMMAND_LONG" not in by_type and by_type["HEARTBEAT"] > 3
    assert len(states) >= 30  # still published (>= 10 Hz)
    assert json.loads(states[-1])["schema"] == "smpc.vehicle.state/1"
    assert any("diag" in r for r in read_log(f.log))  # still computed and logged


def test_no_arm_waits_for_the_pilot_then_flies(tmp_path: Path) -> None:
    """(9) --no-arm: nothing happens until the pilot arms and switches; then the daemon flies.
    Nothing is looked for over 3 s of the vehicle's truth from the moment the daemon says it
    waits for the pilot (its wait_pilot phase), so that a daemon that armed, commanded or
    climbed there fails; the pilot's arming in OFFBOARD then shows the daemon was streaming
    (PX4 refuses it without a live setpoint stream)."""
    with LoopbackFlight(tmp_path, daemon_args=["--no-arm"]) as f:
        pilot = Client(f.gcs_remote)
        try:
            waiting = f.daemon.wait_event("phase", 30.0, lambda e: e["new"] == "wait_pilot")  # type: ignore[union-attr]
            tr = _wait_truth(f, lambda tr: tr["t_unix_s"][-1] > waiting.t + 3.0, 20.0)
            window = tr["t_unix_s"] >= waiting.t
            assert window.sum() > 100  # 3 s of the 50 Hz truth
            assert tr["armed"][window].max() == 0 and tr["z_enu_m"][window].max() == 0.0
            assert "COMMAND" not in f.mock.output()  # type: ignore[union-attr]
            assert f.daemon.events("preflight_passed") == [] and f.daemon.events("armed") == []  # type: ignore[union-attr]
            pilot.heartbeat()
            assert pilot.command(176, 1, 6, 0) == 0 and pilot.wait_mode(6, timeout=3.0)
            assert pilot.command(400, 1) == 0
            tr = _wait_truth(f, lambda tr: tr["z_enu_m"][-1] > 3.0, 20.0)
            f.daemon.send_signal(signal.SIGTERM)  # type: ignore[union-attr]
            code = f.wait_daemon_exit(15.0)
        finally:
            pilot.close()
    assert code == 0
    assert tr["mode"][-1] == "OFFBOARD"


def test_stale_telemetry_hover_then_stop_commanding(tmp_path: Path) -> None:
    """Telemetry stops in flight: a level hover for a short while, then no setpoints; PX4's
    offboard-loss failsafe takes over, and the daemon does not fight it when telemetry returns.
    The gap (all of the mock's streams, HEARTBEAT too) is in the mock's time: it starts at 12 s,
    3 s after the vehicle is in the air here (9 s). At 9 s, a loaded CI machine still had the
    daemon waiting for the HEARTBEAT that confirms arming, and the gap fell before the flight."""
    gap_s = 12.0
    with LoopbackFlight(tmp_path, mock_args=["--telemetry-gap", f"{gap_s:g}:4"]) as f:
        t_air = f.mock.wait_event("mock.in_air", 20.0).t  # type: ignore[union-attr]
        assert t_air < gap_s - 0.5, f"in the air at {t_air:.1f} s: the gap at {gap_s:g} s would not be in flight"
        t_fs = f.mock.wait_event("mock.failsafe", 15.0).t  # type: ignore[union-attr]
        code = f.wait_daemon_exit(20.0)
    d = f.daemon
    assert d is not None
    assert len(d.events("telemetry_stale")) == 1
    assert "telemetry stale" in d.events("stopped_commanding")[0]["why"]
    assert code == 3 and [e["mode"] for e in d.events("left_offboard")] == ["POSCTL"]
    # stale after 0.3 s, hover 0.5 s, then 1.0 s without setpoints: about 1.8 s after the gap began
    assert gap_s + 1.0 < t_fs < gap_s + 3.0
    tr = f.truth()
    assert float(np.min(tr["z_enu_m"][tr["t_unix_s"] > tr["t_unix_s"][0] + gap_s])) > 1.0  # never fell


@pytest.mark.long  # CI time: wgs84 decoding is tests/test_types_wire.py, the GPS placement the two tests above
def test_flies_from_wgs84_detections(tmp_path: Path) -> None:
    """Detections as lat/lon (the publisher's --frame wgs84): the daemon places them with the
    scenario's anchor and flies around the obstacle as from world ENU ones."""
    with LoopbackFlight(tmp_path, publisher_args=["--frame", "wgs84"]) as f:
        code = f.wait_daemon_exit(90.0)
    assert code == 0
    summary = f.summary()
    assert summary is not None and summary["feed"]["accepted"] > 100 and summary["feed"]["rejected"] == {}
    s = f.score()
    assert s.goal_reached and s.min_clearance_m > -0.5


def _log_sources(log: Path) -> dict[str, set[str]]:
    """Per obstacle id, the sources the flight log shows the controller was given."""
    out: dict[str, set[str]] = {}
    for r in read_log(log):
        for tr in r.get("tracks", []):
            out.setdefault(tr["id"], set()).add(tr.get("source", "?"))
    return out


def test_flies_from_tracks_alone(tmp_path: Path) -> None:
    """The obstacle-tracker publisher (--publish tracks, the IMM tracker) and no detections:
    the daemon predicts the obstacle from the tracks and flies the short scenario clear of it."""
    with LoopbackFlight(tmp_path, publisher_args=["--publish", "tracks"]) as f:
        code = f.wait_daemon_exit(90.0)
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    summary = f.summary()
    assert summary is not None and summary["feed"]["rejected"] == {}
    src = summary["feed"]["sources"]
    assert src["from_tracks"] == ["o1"] and src["tracks_accepted"] > 100 and src["shadowed"] == {}
    assert _log_sources(f.log) == {"o1": {"track"}}
    modes = [tr["modes"] for r in read_log(f.log) for tr in r.get("tracks", []) if "modes" in tr]
    assert modes and modes[-1]["static"] > 0.5  # the paper's gaussian obstacle: the static model
    s = f.score()
    assert s.goal_reached and s.collisions == 0 and s.min_clearance_m > 0.0, s


@pytest.mark.long  # CI time: the per-id choice is tests/test_sources.py; tracks alone fly above
def test_flies_from_tracks_and_detections_mixed(tmp_path: Path) -> None:
    """Two obstacles, o1 sent as tracks and o2 as detections (--tracks-only o1): each is
    predicted from its own source and the flight is clear of both."""
    text = (REPO_ROOT / "scenarios" / "short.toml").read_text()
    scenario = tmp_path / "two.toml"
    scenario.write_text(text + '\n[[obstacles]]\nid = "o2"\ncenter_enu_m = [24.0, -3.5]\nradius_m = 1.5\n'
                               'motion = "gaussian"\ncovariance_m2 = [[0.1, 0.0], [0.0, 0.1]]\nredraw_hz = 10.0\n')
    with LoopbackFlight(tmp_path, scenario=str(scenario),
                        publisher_args=["--publish", "tracks", "--tracks-only", "o1"]) as f:
        code = f.wait_daemon_exit(90.0)
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    summary = f.summary()
    assert summary is not None and summary["feed"]["rejected"] == {}
    assert summary["feed"]["sources"]["from_tracks"] == ["o1"]
    assert _log_sources(f.log) == {"o1": {"track"}, "o2": {"detections"}}
    s = f.score()
    assert s.goal_reached and s.collisions == 0 and s.min_clearance_m > 0.0, s


@pytest.mark.long  # CI time: the policy's part is tests/test_policy.py -k no_progress
def test_an_obstacle_on_the_goal_ends_in_a_hold_with_exit_4(tmp_path: Path) -> None:
    """Issue 13's obstacle placed on the goal: the vehicle stops short of it; after
    flight.no_progress_timeout_s without progress the daemon asks for Hold and exits 4."""
    text = (REPO_ROOT / "scenarios" / "short.toml").read_text().replace("center_enu_m = [15.0, 0.3]",
                                                                         "center_enu_m = [30.0, 0.0]")
    scenario = tmp_path / "blocked.toml"
    scenario.write_text(text)
    with LoopbackFlight(tmp_path, scenario=str(scenario),
                daemon_args=["--set", "flight.no_progress_timeout_s=5"]) as f:
        code = f.wait_daemon_exit(90.0)
        f.mock.wait_event("mock.mode", 10.0, lambda e: e["new"] == "AUTO.LOITER")  # type: ignore[union-attr]
    d = f.daemon
    assert d is not None and code == 4, d.output()[-2000:]
    assert len(d.events("no_progress")) == 1
    s = f.score()
    assert not s.goal_reached and s.collisions == 0, s


@pytest.mark.long  # CI time: the choice is tested without processes in tests/test_sources.py
def test_both_ways_for_one_obstacle_the_track_is_used_and_the_detections_counted(tmp_path: Path) -> None:
    """--publish both: every detection of o1 also goes out as a track; the daemon uses the
    track, counts the detections as shadowed, and says so once."""
    with LoopbackFlight(tmp_path, publisher_args=["--publish", "both"]) as f:
        code = f.wait_daemon_exit(90.0)
    assert code == 0, f.daemon.output()[-2000:]  # type: ignore[union-attr]
    summary = f.summary()
    assert summary is not None
    src = summary["feed"]["sources"]
    assert src["both"] == {"o1": "track"} and src["shadowed"]["detections"] > 100 and src["switches"] == 0, src
    assert f.daemon.output().count("both a track and detections; using the track") == 1  # type: ignore[union-attr]
    assert _log_sources(f.log) == {"o1": {"track"}}
    s = f.score()
    assert s.goal_reached and s.collisions == 0, s
