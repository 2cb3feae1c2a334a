"""Benchmark of the daemon's control loop in loopback, against the same step in one process.

    python -m tools.bench_loop [--scenario scenarios/env1.toml] [--rates 50] [--runs 1] [--json]

For each rate, flies the loopback demo (mock PX4, publisher, daemon on free ports) and reads
the daemon's summary event: the SMPC step as the daemon times it (p50/p99), the whole tick,
overruns, the latency from the LOCAL_POSITION_NED the tick used to its setpoint. Its peers in
the same run: the step on a recorded environment-1 sequence in one idle process, back to
back (tools.bench_solver's figure) and paced at the rate with a sleep between steps (what a
control loop pays for the caches and cores going idle between ticks), and the ratios.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.core.control.controller import SmpcController
from smpc_offboard.core.missions import Mission
from smpc_offboard.io.flightlog import read_log
from tools import demo
from tools.bench_solver import record
from tools.procs import free_ports


def replay(rate_hz: float | None, steps: int = 600) -> tuple[float, float]:
    """(p50, p99) ms of the default step on a recorded environment-1 flight; paced at
    rate_hz with a sleep between steps, or back to back (None)."""
    sc, cfg, seq = record("attitude", 30, 10, steps, seed=0)
    ctl = SmpcController(replace(cfg, solver="daqp"), Mission(sc.mission, sc.vehicle.start_enu_m))
    out = []
    nxt = time.perf_counter()
    for st, preds in seq:
        if rate_hz:
            nxt += 1.0 / rate_hz
            time.sleep(max(0.0, nxt - time.perf_counter()))
        t0 = time.perf_counter()
        ctl.step(st.t, st, preds)
        out.append((time.perf_counter() - t0) * 1e3)
    a = np.asarray(out[20:])
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def fly(scenario: str, rate: float, extra: list[str]) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        base = max(20000, min(free_ports(1, "udp")[0], 60000))
        out = Path(tmp)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            demo.main([scenario, "--base-port", str(base), "--out", str(out), "--json", "--quiet",
                       "--daemon-arg=--rate", f"--daemon-arg={rate:g}", *[f"--daemon-arg={x}" for x in extra]])
        result = json.loads(buf.getvalue().strip().splitlines()[-1])
        summ = next((e for e in read_log(out / "flight.mcap", "/smpc/event") if e.get("kind") == "summary"), None)
    if summ is None:
        raise RuntimeError("the daemon wrote no summary event")
    return {"rate_hz": rate, "step_ms_p50": summ["step_ms_p50"], "step_ms_p99": summ["step_ms_p99"],
            "tick_ms_p50": summ["tick_ms_p50"], "tick_ms_p99": summ["tick_ms_p99"],
            "latency_ms_p50": summ["latency_ms_p50"], "latency_ms_p99": summ["latency_ms_p99"],
            "overruns": summ["tick_overruns"], "ticks": summ["ticks"], "gate_waits": summ.get("gate_waits"),
            "goal_reached": result["goal_reached"], "collisions": result["collisions"]}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.bench_loop", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/env1.toml")
    ap.add_argument("--rates", type=float, nargs="+", default=[50.0])
    ap.add_argument("--runs", type=int, default=1, help="flights per rate")
    ap.add_argument("--daemon-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a daemon config key for the flights (e.g. loop.tick_priority=false)")
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    extra = [x for kv in a.daemon_set for x in ("--set", kv)]
    for rate in a.rates:
        for run in range(a.runs):
            row = fly(a.scenario, rate, extra)
            b2b, paced = replay(None), replay(rate)
            row.update({"run": run, "replay_b2b_ms_p50": round(b2b[0], 3), "replay_b2b_ms_p99": round(b2b[1], 3),
                        "replay_paced_ms_p50": round(paced[0], 3), "replay_paced_ms_p99": round(paced[1], 3),
                        "step_p99_over_b2b_p99": round(row["step_ms_p99"] / b2b[1], 2),
                        "step_p99_over_paced_p99": round(row["step_ms_p99"] / paced[1], 2)})
            if a.json:
                print(json.dumps(row), flush=True)
            else:
                print(f"{rate:4.0f} Hz run {run}: daemon step p50/p99 {row['step_ms_p50']}/{row['step_ms_p99']} ms, "
                      f"tick p50/p99 {row['tick_ms_p50']}/{row['tick_ms_p99']} ms, overruns {row['overruns']}/"
                      f"{row['ticks']}, latency p99 {row['latency_ms_p99']} ms | one process: back to back "
                      f"{b2b[0]:.3f}/{b2b[1]:.3f} ms, paced {paced[0]:.3f}/{paced[1]:.3f} ms | daemon p99 = "
                      f"{row['step_p99_over_b2b_p99']}x back to back, {row['step_p99_over_paced_p99']}x paced",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
