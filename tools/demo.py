"""The loopback demo flight: mock PX4, obstacle publisher and the daemon, real MAVLink and Zenoh.

    python -m tools.demo [SCENARIO] [--seed N] [--base-port P] [--out DIR] [--json] [--timeout S]
        [--publish detections|tracks|both] [--ros2 [--ros2-flood HZ]]
    python -m tools.demo --fleet N [SCENARIO] [--radius R] [--router-port P]   # tools/fleet_demo.py

Starts `mock-vehicle` and the obstacle publisher (both with --truth-log) and the daemon as
child processes from the checkout, each awaited by its READY line; shows the daemon's
progress; stops the children in reverse order with SIGTERM; prints a summary scored from the
two truth logs (collisions counted at 10 Hz) and, with --json, one JSON object last; writes
the flight log (MCAP) and its plots. `--publish tracks` feeds the daemon tracks from the
obstacle-tracker publisher instead of raw detections (its tracker's model: auto). `--ros2`
flies from ROS 2 detections alone: a router stands in for rmw_zenohd, tools.ros2_publisher
sends vision_msgs/msg/Detection3DArray and the daemon's bridge (ros2.enabled) feeds them to its
tracker; `--ros2-flood HZ` adds a flood of HZ Detection3DArray messages of 10 detections each
(far outside the world: decoded, checked and refused) to load the bridge while it flies.
Ports: by default PX4 SITL's (14580 -> 14540, 18570 -> 14550) and zenoh 7447; --base-port P
moves them to P (mock offboard), P+1 (daemon), P+2 (mock GCS), P+3 (GCS), P+4 (zenoh),
P+5 (the ROS 2 router; with --ros2 and PX4's defaults the router has 7447, the daemon's native
peer 7448).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from smpc_offboard.contracts.scenario import load_scenario
from tools import fleet_demo
from tools.loopback import LoopbackFlight, LoopbackPorts
from tools.procs import ChildError, start_child


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", default="scenarios/env1.toml")
    ap.add_argument("--seed", type=int, default=1, help="seeds the mock's gusts/noise and the obstacles")
    ap.add_argument("--base-port", type=int, help="move every port (see above)")
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object, last")
    ap.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    ap.add_argument("--wind", action="store_true", help="Dryden gusts on the mock")
    ap.add_argument("--quiet", action="store_true", help="no live progress")
    ap.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                    help="serve the flight live to Foxglove (open ws://HOST:PORT in Foxglove)")
    ap.add_argument("--publish", choices=["detections", "tracks", "both"], default="detections",
                    help="what the obstacle publisher sends the daemon")
    ap.add_argument("--ros2", action="store_true", help="obstacles from ROS 2 detections alone (rmw_zenoh's wire)")
    ap.add_argument("--ros2-flood", type=float, default=0.0, metavar="HZ",
                    help="with --ros2: also flood the bridge with HZ Detection3DArray messages of 10 detections")
    ap.add_argument("--daemon-arg", action="append", default=[], help="extra argument for the daemon")
    ap.add_argument("--publisher-arg", action="append", default=[], help="extra argument for the publisher")
    fleet_demo.add_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.fleet:
        if a.out == Path("runs/demo"):
            a.out = Path("runs/demo-fleet")
        return fleet_demo.main(a)
    sc = load_scenario(a.scenario)
    ports = LoopbackPorts.at(a.base_port) if a.base_port else LoopbackPorts.px4_defaults(a.ros2)
    echo = not a.quiet
    summary: dict[str, Any] = {}
    codes: dict[str, int] = {}
    t_start = time.monotonic()
    flight = LoopbackFlight(a.out, a.scenario, seed=a.seed, ports=ports, echo_daemon=echo,
                            mock_args=["--wind"] if a.wind else [],
                            daemon_args=[*(["--foxglove", a.foxglove] if a.foxglove else []), *a.daemon_arg],
                            publisher_args=[*([] if a.ros2 else ["--publish", a.publish]), *a.publisher_arg],
                            ros2=a.ros2)
    try:
        flight.__enter__()
        if a.ros2 and a.ros2_flood > 0:
            flight.kids.add(start_child("ros2-flood", "tools.ros2_bench", [
                "flood", "--router", ports.router_endpoint, "--rate", f"{a.ros2_flood:g}"]))
    except ChildError as e:
        print(f"demo: a child failed to start: {e}", file=sys.stderr)
        return 1
    try:
        assert flight.daemon is not None and flight.mock is not None
        left = max(0.0, t_start + a.timeout - time.monotonic())
        try:
            flight.daemon.proc.wait(left)
            timed_out = False
        except subprocess.TimeoutExpired:
            timed_out = True
    finally:
        codes = flight.stop()
    ev = flight.summary()
    if ev is not None:
        summary = dict(ev.fields)
    losses = len(flight.mock.events("mock.failsafe"))
    s = flight.score()
    result: dict[str, Any] = {
        "scenario": sc.name, "seed": a.seed, "publish": "ros2" if a.ros2 else a.publish, **s.as_dict(),
        "step_ms_p50": summary.get("step_ms_p50"), "step_ms_p99": summary.get("step_ms_p99"),
        "solve_ms_p50": summary.get("solve_ms_p50"), "solve_ms_p99": summary.get("solve_ms_p99"),
        "tick_ms_p99": summary.get("tick_ms_p99"), "tick_overruns": summary.get("tick_overruns"),
        "feed": summary.get("feed"), "ros2": _ros2_summary(flight), "ros2_flood_hz": a.ros2_flood,
        "offboard_losses": losses, "daemon_exit": codes.get("smpc-offboard"), "timed_out": timed_out,
        "log": str(flight.log), "vehicle_truth": str(flight.vt), "obstacle_truth": str(flight.ot),
    }
    try:
        from smpc_offboard.io.plots import plot_log

        result["plots"] = [str(p) for p in plot_log(flight.log, a.out / "plots")]
    except (OSError, ValueError) as e:
        result["plots"] = f"not written: {e}"
    if not a.json or echo:
        print("\n== demo summary ==")
        for k, v in result.items():
            if k != "plots":
                print(f"{k:>18}: {v if not isinstance(v, float) else round(v, 3)}")
    if a.json:
        print(json.dumps(result))
    ok = s.goal_reached and not timed_out and codes.get("smpc-offboard") == 0
    return 0 if ok else 1


def _ros2_summary(flight: LoopbackFlight) -> dict[str, Any] | None:
    """The bridge's counts (its ros2_summary event), with --ros2."""
    evs = flight.daemon.events("ros2_summary") if flight.daemon is not None and flight.ros2 else []
    return dict(evs[-1].fields) if evs else None


if __name__ == "__main__":
    sys.exit(main())
