"""The loopback demo flight: mock PX4, obstacle publisher and the daemon, real MAVLink and Zenoh.

    python -m tools.demo [SCENARIO] [--seed N] [--base-port P] [--out DIR] [--json] [--timeout S]

Starts `mock-vehicle` and the obstacle publisher (both with --truth-log) and the daemon as
child processes from the checkout, each awaited by its READY line; shows the daemon's
progress; stops the children in reverse order with SIGTERM; prints a summary scored from the
two truth logs (collisions counted at 10 Hz) and, with --json, one JSON object last; writes
the flight log (MCAP) and its plots.
Ports: by default PX4 SITL's (14580 -> 14540, 18570 -> 14550) and zenoh 7447; --base-port P
moves them to P (mock offboard), P+1 (daemon), P+2 (mock GCS), P+3 (GCS), P+4 (zenoh).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.scenario import load_scenario
from tools.procs import ChildError, Children, start_child
from tools.scoring import score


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
    ap.add_argument("--daemon-arg", action="append", default=[], help="extra argument for the daemon")
    ap.add_argument("--publisher-arg", action="append", default=[], help="extra argument for the publisher")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario(a.scenario)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    if a.base_port:
        p = a.base_port
        off_local, off_remote, gcs_local, gcs_remote, zport = p, p + 1, p + 2, p + 3, p + 4
    else:
        off_local, off_remote, gcs_local, gcs_remote, zport = 14580, 14540, 18570, 14550, 7447
    vt, ot, mcap = out / "vehicle_truth.csv", out / "obstacle_truth.csv", out / "flight.mcap"
    for f in (vt, ot, mcap):
        f.unlink(missing_ok=True)
    endpoint = f"tcp/127.0.0.1:{zport}"
    echo = not a.quiet
    summary_line: dict[str, Any] = {}
    codes: dict[str, int] = {}
    t_start = time.monotonic()
    with Children() as kids:
        try:
            mock = kids.add(start_child("mock-vehicle", "mock_vehicle", [
                "--scenario", a.scenario, "--seed", str(a.seed), "--truth-log", str(vt),
                "--offboard-local-port", str(off_local), "--offboard-remote-port", str(off_remote),
                "--gcs-local-port", str(gcs_local), "--gcs-remote-port", str(gcs_remote),
                *(["--wind"] if a.wind else [])], echo=False))
            daemon = kids.add(start_child("smpc-offboard", "smpc_offboard", [
                "run", "--scenario", a.scenario, "--connection", f"udpin:127.0.0.1:{off_remote}",
                "--zenoh-listen", endpoint, "--log", str(mcap),
                *(["--foxglove", a.foxglove] if a.foxglove else []), *a.daemon_arg], echo=echo))
            kids.add(start_child("obstacle-publisher", "tools.obstacle_publisher", [
                "--scenario", a.scenario, "--seed", str(a.seed), "--connect", endpoint, "--truth-log", str(ot),
                "--summary-every", "0", *a.publisher_arg], echo=False))
        except ChildError as e:
            print(f"demo: a child failed to start: {e}", file=sys.stderr)
            return 1
        deadline = t_start + a.timeout
        while daemon.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        timed_out = daemon.proc.poll() is None
        codes = kids.stop_all()
        m = re.search(r"^SUMMARY (\{.*\})$", daemon.output(), re.M)
        if m:
            summary_line = json.loads(m.group(1))
        losses = len(re.findall(r"failsafe: offboard lost", mock.output()))
    goal = _goal(sc)
    s = score(vt, ot, goal, sc.mission.goal_tolerance_m)
    result: dict[str, Any] = {
        "scenario": sc.name, "seed": a.seed, **s.as_dict(),
        "step_ms_p50": summary_line.get("step_ms_p50"), "step_ms_p99": summary_line.get("step_ms_p99"),
        "solve_ms_p50": summary_line.get("solve_ms_p50"), "solve_ms_p99": summary_line.get("solve_ms_p99"),
        "tick_ms_p99": summary_line.get("tick_ms_p99"), "tick_overruns": summary_line.get("tick_overruns"),
        "offboard_losses": losses, "daemon_exit": codes.get("smpc-offboard"), "timed_out": timed_out,
        "log": str(mcap), "vehicle_truth": str(vt), "obstacle_truth": str(ot),
    }
    try:
        from smpc_offboard.plots import plot_log

        result["plots"] = [str(p) for p in plot_log(mcap, out / "plots")]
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


def _goal(sc: Any) -> np.ndarray:
    from smpc_offboard.missions import Mission

    return Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m)).goal_enu_m


if __name__ == "__main__":
    sys.exit(main())
