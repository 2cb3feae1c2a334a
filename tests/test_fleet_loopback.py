"""Two vehicles, one daemon each, through a real Zenoh router: `tools.demo --fleet 2` (two
mocks speaking real MAVLink over UDP, two daemons as Zenoh clients of a router, tools.ros2_router,
zenohd's stand-in, the obstacle publisher a third client), the swap through environment 1's
middle obstacle: each daemon hears the other's plans through the router and takes them, both
reach their goals, and they never meet."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tools import demo
from tools.procs import free_ports
from tools.scoring import read_vehicle_truth, score_truth_pairs


def test_two_daemons_share_plans_through_a_router_and_pass(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    (port,) = free_ports(1, "tcp")
    code = demo.main(["--fleet", "2", "--radius", "12", "--router-port", str(port), "--out", str(tmp_path),
                      "--quiet", "--json", "--timeout", "200"])
    out = capsys.readouterr().out
    r = json.loads(out.strip().splitlines()[-1])
    assert code == 0, out[-3000:]
    assert r["goals"] == 2 and r["vv_collisions"] == 0 and r["min_separation_m"] > 1.5, r
    assert r["router"] == f"tcp/127.0.0.1:{port}"
    for v, other in zip(r["per_vehicle"], ("2", "1")):
        assert v["daemon_exit"] == 0 and v["neighbours_heard"] == [other], v
        assert v["plans_accepted"] > 50 and v["plans_published"] > 50, v
    # the shipped client config, on this router: what every daemon was given
    assert f"tcp/127.0.0.1:{port}" in (tmp_path / "fleet-client.json5").read_text()
    # the pairs' score is the truth logs', on a common clock
    truths = [read_vehicle_truth(tmp_path / f"v{i}" / "vehicle_truth.csv") for i in (1, 2)]
    again = score_truth_pairs(truths, np.full(2, 0.5))
    assert again.steps == 0 and round(again.min_distance_m, 3) == r["min_separation_m"]
    t = np.arange(max(tr["t_unix_s"][0] for tr in truths), min(tr["t_unix_s"][-1] for tr in truths), 0.1)
    a, b = (np.column_stack([np.interp(t, tr["t_unix_s"], tr[k]) for k in ("x_enu_m", "y_enu_m", "z_enu_m")])
            for tr in truths)
    both = (np.interp(t, truths[0]["t_unix_s"], truths[0]["armed"]) > 0.5) & \
        (np.interp(t, truths[1]["t_unix_s"], truths[1]["armed"]) > 0.5)
    assert both.sum() > 100
    assert np.linalg.norm(a - b, axis=1)[both].min() == pytest.approx(again.min_distance_m, abs=0.3)
