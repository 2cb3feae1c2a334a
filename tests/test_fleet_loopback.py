"""Two vehicles, one daemon each, through a real Zenoh router: two mocks (real MAVLink over
UDP), two daemons as Zenoh clients of a router (tools.ros2_router, a Zenoh session in router
mode, zenohd's stand-in), the obstacle publisher as a third client. Head on along one line:
each daemon hears the other's plans through the router, takes them, and both reach their
goals without meeting."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tools.loopback import LoopbackFlight
from tools.procs import free_ports, start_child
from tools.scoring import read_vehicle_truth

ROOT = Path(__file__).resolve().parents[1]


def _scenario(path: Path, start_x: float, goal_x: float) -> Path:
    """The short scenario, the vehicle from start_x to goal_x on y = 0, its obstacle moved
    6 m off the line (the two vehicles meet in free space; the feed still has an obstacle)."""
    text = (ROOT / "scenarios/short.toml").read_text()
    text = text.replace("start_enu_m = [0.0, 0.0, 0.0]", f"start_enu_m = [{start_x}, 0.0, 0.0]")
    text = text.replace("waypoints_enu_m = [[0.0, 0.0, 5.0], [30.0, 0.0, 5.0]]",
                        f"waypoints_enu_m = [[{start_x}, 0.0, 5.0], [{goal_x}, 0.0, 5.0]]")
    text = text.replace("center_enu_m = [15.0, 0.3]", "center_enu_m = [15.0, 8.0]")
    assert text.count(f"{goal_x}, 0.0, 5.0]]") == 1 and "[15.0, 8.0]" in text
    path.write_text(text)
    return path


def test_two_daemons_share_plans_through_a_router_and_pass(tmp_path: Path) -> None:
    (router_port,) = free_ports(1, "tcp")
    router = f"tcp/127.0.0.1:{router_port}"
    client = tmp_path / "client.json5"
    shipped = (ROOT / "config/zenoh/fleet-client.json5").read_text()   # the shipped one, on this test's port
    assert shipped.count("tcp/127.0.0.1:7447") == 1
    client.write_text(shipped.replace("tcp/127.0.0.1:7447", router))
    scen = [_scenario(tmp_path / "v1.toml", 0.0, 30.0), _scenario(tmp_path / "v2.toml", 30.0, 0.0)]
    flights = [LoopbackFlight(tmp_path / f"v{i + 1}", scenario=str(scen[i]), seed=i + 1,
                              daemon_args=["--zenoh-config", str(client), "--vehicle-id", str(i + 1)],
                              publisher_args=["--connect", router], start_publisher=(i == 0))
               for i in range(2)]
    rt = start_child("fleet-router", "tools.ros2_router", ["--listen", router])
    try:
        with flights[0] as a, flights[1] as b:
            codes = [a.wait_daemon_exit(150.0), b.wait_daemon_exit(150.0)]
            heard = [f.daemon.events("neighbour_heard") for f in (a, b)]  # type: ignore[union-attr]
            summaries = [f.summary() for f in (a, b)]
    finally:
        rt.stop()
    outs = [f.daemon.output()[-3000:] for f in flights]  # type: ignore[union-attr]
    assert codes == [0, 0], outs
    assert [[e["vehicle"] for e in h] for h in heard] == [["2"], ["1"]], outs
    for s in summaries:
        assert s is not None and s["goal_reached"], outs
        fleet = s["fleet"]
        assert fleet["accepted"] > 50 and fleet["published"] > 50, fleet
    # the two vehicles' true paths on common times: never closer than their two radii (1 m)
    ta, tb = (read_vehicle_truth(f.vt) for f in flights)
    t = np.arange(max(ta["t_unix_s"][0], tb["t_unix_s"][0]), min(ta["t_unix_s"][-1], tb["t_unix_s"][-1]), 0.05)
    pa = np.column_stack([np.interp(t, ta["t_unix_s"], ta[k]) for k in ("x_enu_m", "y_enu_m", "z_enu_m")])
    pb = np.column_stack([np.interp(t, tb["t_unix_s"], tb[k]) for k in ("x_enu_m", "y_enu_m", "z_enu_m")])
    armed = (np.interp(t, ta["t_unix_s"], ta["armed"]) > 0.5) & (np.interp(t, tb["t_unix_s"], tb["armed"]) > 0.5)
    gap = np.linalg.norm(pa - pb, axis=1)[armed]
    assert armed.sum() > 100 and gap.min() > 1.5, gap.min()
