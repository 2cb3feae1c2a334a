"""Real-time factor of the mock's plant and autopilot (no sockets): simulated s per wall s.

    python -m tools.bench_mock [--rates 250 1000] [--seconds 10]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mock_vehicle import frames as fr
from mock_vehicle.autopilot import Autopilot
from smpc_offboard.contracts.scenario import load_scenario


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.bench_mock", description=__doc__)
    ap.add_argument("--rates", type=float, nargs="+", default=[250.0, 1000.0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--wind", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    sc = load_scenario("scenarios/short.toml")
    q = fr.q_enu_flu_to_ned_frd(np.array([1.0, 0.0, 0.0, 0.0]))
    for rate in a.rates:
        apx = Autopilot(sc, rate_hz=rate, wind=a.wind)
        for _ in range(int(1.2 * rate)):  # proof of life, then OFFBOARD, arm, climb
            apx.on_attitude_target(q, 0.1, 7)
            apx.step()
        apx.command(176, (1, 6, 0))
        apx.command(400, (1,))
        n = int(a.seconds * rate)
        t0 = time.perf_counter()
        for i in range(n):
            if i % max(1, int(rate / 50)) == 0:
                apx.on_attitude_target(q, 0.6, 7)
            apx.step()
        wall = time.perf_counter() - t0
        print(f"{rate:6.0f} Hz: {a.seconds / wall:6.1f} x real time ({wall / n * 1e6:.1f} us per step)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
