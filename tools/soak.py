"""Endurance: one long loopback flight (mock, publisher, daemon) on a looping mission.

    python -m tools.soak [--minutes 20] [--out runs/soak] [--stats-every 60] [--json]

The short scenario's world with a square of 30 x 10 m flown lap after lap (its obstacle on
the first leg) for about --minutes; the daemon's `loop_stats` events (every --stats-every s:
tick p50/p99/max, overruns, RSS) are printed per window as they come, and at the end: the
RSS growth from the first window to the last, the spread of the per-window tick p99, the
overruns, the vehicle's offboard losses, collisions. Targets (issue 13): RSS growth < 10 %,
no offboard loss, p99 steady. Not in CI (it takes its minutes).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from smpc_offboard.contracts.events import Event
from tools.loopback import LoopbackFlight
from tools.procs import REPO_ROOT

LAP = [(0.0, 0.0, 5.0), (30.0, 0.0, 5.0), (30.0, 10.0, 5.0), (0.0, 10.0, 5.0), (0.0, 0.0, 5.0)]
LAP_M = 80.0


def soak_scenario(minutes: float, path: Path, speed_m_s: float = 3.0) -> Path:
    """The short scenario with a looping waypoint mission of about `minutes`."""
    text = (REPO_ROOT / "scenarios" / "short.toml").read_text()
    laps = max(1, round(minutes * 60.0 * speed_m_s / LAP_M))
    pts = [LAP[0]] + [p for _ in range(laps) for p in LAP[1:]]
    start, end = text.index("[mission]"), text.index("[detector]")
    mission = ('[mission]\nkind = "waypoints"\nwaypoints_enu_m = [' + ", ".join(f"[{x}, {y}, {z}]" for x, y, z in pts)
               + f"]\nspeed_m_s = {speed_m_s}\ngoal_tolerance_m = 1.0\n\n")
    path.write_text(text[:start] + mission + text[end:])
    return path


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.soak", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--stats-every", type=float, default=60.0, help="seconds per loop_stats window")
    ap.add_argument("--json", action="store_true", help="the result as one JSON object, last")
    return ap


def _terminate(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt  # so that the flight's children are stopped by pid on the way out


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    a.out.mkdir(parents=True, exist_ok=True)
    sc = soak_scenario(a.minutes, a.out / "soak.toml")
    flight = LoopbackFlight(a.out, str(sc.resolve()), seed=1,
                            daemon_args=["--set", f"loop.stats_every_s={a.stats_every}",
                                         "--set", f"flight.no_progress_timeout_s={max(60.0, a.stats_every)}"])
    windows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with flight:
        assert flight.daemon is not None
        seen = 0
        while flight.daemon.proc.poll() is None and time.monotonic() - t0 < a.minutes * 60.0 + 300.0:
            evs: list[Event] = flight.daemon.events("loop_stats")
            for e in evs[seen:]:
                w = dict(e.fields)
                windows.append(w)
                print(f"minute {len(windows) * a.stats_every / 60:5.1f}: tick p99 {w['tick_ms_p99']:.2f} ms, "
                      f"max {w['tick_ms_max']:.1f} ms, overruns {w['overruns']}, RSS {w['rss_mb']:.1f} MB", flush=True)
            seen = len(evs)
            time.sleep(1.0)
        timed_out = flight.daemon.proc.poll() is None
    assert flight.mock is not None
    summary = flight.summary()
    s = flight.score()
    p99 = [float(w["tick_ms_p99"]) for w in windows]
    rss = [float(w["rss_mb"]) for w in windows]
    result = {
        "minutes": round((time.monotonic() - t0) / 60.0, 2), "windows": len(windows),
        "rss_first_mb": rss[0] if rss else None, "rss_last_mb": rss[-1] if rss else None,
        "rss_growth_pct": round(100.0 * (rss[-1] - rss[0]) / rss[0], 2) if len(rss) >= 2 else None,
        "tick_p99_ms_min": min(p99) if p99 else None, "tick_p99_ms_max": max(p99) if p99 else None,
        "overruns": summary["tick_overruns"] if summary else None,
        "offboard_losses": len(flight.mock.events("mock.failsafe")),
        "goal_reached": s.goal_reached, "collisions": s.collisions, "min_clearance_m": round(s.min_clearance_m, 3),
        "daemon_exit": flight.daemon.proc.returncode if flight.daemon else None, "timed_out": timed_out,
    }
    print("\n== soak ==")
    for k, v in result.items():
        print(f"{k:>18}: {v}")
    if a.json:
        print(json.dumps(result))
    ok = (not timed_out and result["offboard_losses"] == 0 and result["rss_growth_pct"] is not None
          and result["rss_growth_pct"] < 10.0)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
