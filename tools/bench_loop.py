"""Benchmark of the daemon's control loop in loopback: tick time and state-to-setpoint latency.

    python -m tools.bench_loop [--rates 50 100] [--scenario scenarios/short.toml] [--json]

For each rate, flies the loopback demo (mock PX4, publisher, daemon on free ports) and reads
the daemon's SUMMARY: tick time p50/p99 (the whole tick: state, predictions, SMPC step,
send), overruns, and the latency from the LOCAL_POSITION_NED the tick used to its setpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

from tools import demo
from tools.procs import free_ports


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.bench_loop", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0])
    ap.add_argument("--scenario", default="scenarios/short.toml")
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    rows = []
    for rate in a.rates:
        with tempfile.TemporaryDirectory() as tmp:
            base = free_ports(1, "udp")[0]
            base = max(20000, min(base, 60000))
            out = Path(tmp)
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                demo.main([a.scenario, "--base-port", str(base), "--out", str(out), "--json", "--quiet",
                           "--daemon-arg=--rate", f"--daemon-arg={rate:g}"])
            result = json.loads(buf.getvalue().strip().splitlines()[-1])
            log = (out / "flight.mcap")
            from smpc_offboard.flightlog import read_log

            summ = None
            for ev in read_log(log, "/smpc/event"):
                if ev["text"].startswith("summary "):
                    summ = json.loads(ev["text"][len("summary "):])
        assert summ is not None
        row = {"rate_hz": rate, "tick_ms_p50": summ["tick_ms_p50"], "tick_ms_p99": summ["tick_ms_p99"],
               "latency_ms_p50": summ["latency_ms_p50"], "latency_ms_p99": summ["latency_ms_p99"],
               "solve_ms_p50": summ["solve_ms_p50"], "solve_ms_p99": summ["solve_ms_p99"],
               "overruns": summ["tick_overruns"], "ticks": summ["ticks"], "goal_reached": result["goal_reached"]}
        rows.append(row)
        print(json.dumps(row) if a.json else
              f"{rate:5.0f} Hz: tick p50 {row['tick_ms_p50']} ms p99 {row['tick_ms_p99']} ms, latency p50 "
              f"{row['latency_ms_p50']} ms p99 {row['latency_ms_p99']} ms, overruns {row['overruns']}/{row['ticks']}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
