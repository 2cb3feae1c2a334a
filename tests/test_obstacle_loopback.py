"""Real Zenoh sessions and a real publisher process on loopback, free ports."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from smpc_offboard.core.tracking.tracker import ObstacleTracker
from smpc_offboard.io.zenoh_feed import ObstacleFeed, make_config
from tools.procs import free_tcp_port, start_child, wait_until

pytestmark = pytest.mark.loopback
ROOT = Path(__file__).resolve().parents[1]


def _ten_obstacle_scenario(tmp: Path) -> Path:
    base = (ROOT / "scenarios/short.toml").read_text().split("[[obstacles]]")[0]
    obs = "".join(
        f'[[obstacles]]\nid = "o{i}"\ncenter_enu_m = [{5.0 * i:.1f}, 10.0]\nradius_m = 1.0\n'
        f'covariance_m2 = [[0.25, 0.0], [0.0, 0.25]]\nredraw_hz = 20.0\n\n' for i in range(10))
    p = tmp / "ten.toml"
    assert "[detector]\nrate_hz = 20.0" in base  # the rate the test's figures assume
    p.write_text(base + obs)
    return p




def test_publisher_to_feed_rates_and_malformed_flood(tmp_path: Path) -> None:
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    daemon_like = zenoh.open(make_config("peer", listen=[endpoint]))
    tracker = ObstacleTracker()
    feed = ObstacleFeed(daemon_like, tracker)
    feed.start()
    truth: list[bytes] = []
    sub_truth = daemon_like.declare_subscriber("smpc/obstacles/*/truth", lambda s: truth.append(s.payload.to_bytes()))
    truth_log = tmp_path / "truth.csv"
    pub = start_child("publisher", "tools.obstacle_publisher", [
        "--scenario", str(_ten_obstacle_scenario(tmp_path)), "--connect", endpoint, "--seed", "4",
        "--truth-log", str(truth_log), "--summary-every", "0"])
    try:
        assert pub.ready["obstacles"] == "10"
        wait_until(lambda: feed.track_count() == 10, 10.0, "every obstacle tracked")  # subscriber matched
        a0, t_start = feed.stats_dict()["accepted"], time.monotonic()
        wait_until(lambda: time.monotonic() - t_start >= 5.0, 6.0, "5 s of detections")
        a1, t_end = feed.stats_dict()["accepted"], time.monotonic()
        rate = (a1 - a0) / (t_end - t_start)
        assert rate >= 0.95 * 20 * 10, rate
        assert set(tracker.tracks) == {f"o{i}" for i in range(10)}

        # 10,000 malformed payloads from another client, congestion control BLOCK
        flooder = zenoh.open(make_config("client", connect=[endpoint], connect_timeout_s=5.0))
        bad = flooder.declare_publisher("smpc/obstacles/x1/detection", congestion_control=zenoh.CongestionControl.BLOCK)
        good = json.loads(b'{"schema":"smpc.obstacle.detection/1","id":"x1","stamp":1.0,"frame":"world_enu",'
                          b'"shape":"cylinder","position":[0.0,0.0],"radius":1.0}')
        variants = [b"{nope", b"[]", json.dumps({**good, "schema": "other/1"}).encode(),
                    json.dumps({**good, "frame": "local_ned"}).encode(), json.dumps({**good, "radius": -1}).encode(),
                    json.dumps({**good, "position": [1.0]}).encode(),
                    json.dumps({**good, "measurement_covariance": [[1, 2], [2, 1]]}).encode(),
                    b'{"schema":"smpc.obstacle.detection/1","id":"x1","stamp":1.0,"frame":"world_enu",'
                    b'"shape":"cylinder","position":[Infinity,0.0],"radius":1.0}']
        # matched once a probe arrives: a detection of another id on x1's key, rejected as "id",
        # a cause the flood does not use
        probe = json.dumps({**good, "id": "zz", "stamp": time.time()}).encode()  # recent: not refused as old

        def flood_rejects() -> int:
            return sum(v for k, v in feed.stats_dict()["rejected"].items() if k != "id")

        wait_until(lambda: (bad.put(probe), feed.stats_dict()["rejected"].get("id", 0) > 0)[1], 10.0,
              "the flooder's publisher matched")
        r0, acc_before = flood_rejects(), feed.stats_dict()["accepted"]
        n = 10_000
        for i in range(n):
            bad.put(variants[i % len(variants)])
        wait_until(lambda: flood_rejects() - r0 >= n, 20.0, "every malformed payload counted")
        st = feed.stats_dict()
        counted, causes, acc_after = flood_rejects() - r0, st["rejected"], st["accepted"]
        assert counted == n, (counted, causes)
        assert {"parse", "not_object", "schema", "frame", "radius", "type", "covariance", "non_finite"} <= set(causes)
        # valid detections kept flowing (200/s): 100 more within a few seconds
        wait_until(lambda: feed.stats_dict()["accepted"] > max(acc_after, acc_before + 100), 5.0, "valid detections")
        assert "x1" not in tracker.tracks
        flooder.close()
        assert len(truth) > 10 * 10  # truth at >= 10 Hz per obstacle
    finally:
        code = pub.stop()
        sub_truth.undeclare()
        feed.stop()
        daemon_like.close()
    assert code == 0
    rows = truth_log.read_text().splitlines()
    assert rows[0] == "t_unix_s,id,x_enu_m,y_enu_m,radius_m" and len(rows) > 100
