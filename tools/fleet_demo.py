"""The fleet's loopback demo: N mocks and N daemons around one Zenoh router (`tools.demo --fleet N`).

    python -m tools.demo --fleet N [SCENARIO] [--radius R] [--seed K] [--router-port P]
        [--out DIR] [--json] [--timeout S] [--daemon-arg ARG ...]

The antipodal swap of tools.fleet_sim (N vehicles on a circle of --radius about the world's
middle obstacle, each to the opposite point at one height) flown by real processes: a Zenoh
router (tools.ros2_router, zenohd's stand-in) on --router-port (Zenoh's default 7447), the
obstacle publisher as its client, and per vehicle a mock (its own scenario, written to
DIR/vehicleI.toml, its own free ports) and a daemon with `--vehicle-id I` as a client of the
router (config/zenoh/fleet-client.json5, on that port). Every plan goes through the router.
Each daemon writes its flight log (DIR/vI/flight.mcap: its vehicle, its plan, the others as
the obstacles it avoided). The summary: per vehicle the goal, collision steps with obstacles,
the tick's p99, the neighbours it heard and the plans it took; for the fleet the
vehicle-vehicle collision steps and the least separation (tools.scoring.score_truth_pairs on
the mocks' truth logs). Exit 0 when every vehicle reached its goal, every daemon exited 0 and
no two vehicles met.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.contracts.scenario import load_scenario
from tools.fleet_sim import FleetOptions, swap_scenarios
from tools.loopback import LoopbackFlight
from tools.procs import REPO_ROOT, ChildError, start_child
from tools.scoring import read_vehicle_truth, score_truth_pairs
from tools.worlds import scenario_toml

RADIUS_M = 0.5   # fleet.vehicle_radius_m's default: what each daemon publishes


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--fleet", type=int, default=0, metavar="N", help="fly N vehicles (the swap) around a router")
    # 32 m (tools.fleet_sim's): on environment 1 a circle of 20 m puts two of four starts inside obstacles
    ap.add_argument("--radius", type=float, default=FleetOptions().circle_radius_m,
                    help="--fleet: the swap's circle, m")
    ap.add_argument("--router-port", type=int, default=7447, help="--fleet: the router's TCP port")


def client_config(out: Path, router: str) -> Path:
    """The shipped client config on this router's endpoint."""
    text = (REPO_ROOT / "config/zenoh/fleet-client.json5").read_text().replace("tcp/127.0.0.1:7447", router)
    path = out / "fleet-client.json5"
    path.write_text(text)
    return path


def flights(a: argparse.Namespace, router: str) -> list[LoopbackFlight]:
    world = load_scenario(a.scenario)
    scs = swap_scenarios(world, FleetOptions(vehicles=a.fleet, circle_radius_m=a.radius))
    a.out.mkdir(parents=True, exist_ok=True)
    client = client_config(a.out, router)
    out = []
    for i, sc in enumerate(scs):
        path = a.out / f"vehicle{i + 1}.toml"
        path.write_text(scenario_toml(sc, f"tools.demo --fleet {a.fleet}: vehicle {i + 1} of the swap"))
        out.append(LoopbackFlight(a.out / f"v{i + 1}", str(path), seed=a.seed + i, start_publisher=(i == 0),
                                  daemon_args=["--zenoh-config", str(client), "--vehicle-id", str(i + 1),
                                               *a.daemon_arg],
                                  publisher_args=["--connect", router]))
    for f in out[1:]:
        f.ot = out[0].ot   # one obstacle world: the publisher's truth
    return out


def vehicle_result(i: int, f: LoopbackFlight, code: int | None) -> dict[str, Any]:
    assert f.daemon is not None
    ev = f.summary()
    s = dict(ev.fields) if ev is not None else {}
    score = f.score()
    fleet = s.get("fleet") or {}
    return {"vehicle": str(i + 1), "goal_reached": score.goal_reached, "flight_time_s": score.flight_time_s,
            "collisions": score.collisions, "min_clearance_m": round(score.min_clearance_m, 3),
            "tick_ms_p99": s.get("tick_ms_p99"), "tick_overruns": s.get("tick_overruns"),
            "step_ms_p99": s.get("step_ms_p99"), "daemon_exit": code,
            "neighbours_heard": sorted({e["vehicle"] for e in f.daemon.events("neighbour_heard")}),
            "neighbours_lost": len(f.daemon.events("neighbour_lost")),   # plans too old, heard again later
            "plans_accepted": fleet.get("accepted"), "plans_published": fleet.get("published"),
            "offboard_losses": len(f.mock.events("mock.failsafe")) if f.mock is not None else None}


def main(a: argparse.Namespace) -> int:
    router = f"tcp/127.0.0.1:{a.router_port}"
    fl = flights(a, router)
    codes: list[int | None] = [None] * len(fl)
    t_start = time.monotonic()
    try:
        rt = start_child("fleet-router", "tools.ros2_router", ["--listen", router])
    except ChildError as e:
        print(f"demo: the router did not start: {e}", file=sys.stderr)
        return 1
    try:
        with ExitStack() as stack:
            for f in fl:
                stack.enter_context(f)
            if not a.quiet:
                print(f"demo --fleet: {len(fl)} vehicles flying the swap (router {router})", flush=True)
            for k, f in enumerate(fl):
                try:
                    codes[k] = f.wait_daemon_exit(max(1.0, t_start + a.timeout - time.monotonic()))
                except TimeoutError:
                    codes[k] = None
    except ChildError as e:
        print(f"demo: a child failed to start: {e}", file=sys.stderr)
        return 1
    finally:
        rt.stop()
    per = [vehicle_result(i, f, codes[i]) for i, f in enumerate(fl)]
    pairs = score_truth_pairs([read_vehicle_truth(f.vt) for f in fl], np.full(len(fl), RADIUS_M))
    result = {"vehicles": len(fl), "scenario": load_scenario(a.scenario).name, "seed": a.seed, "radius_m": a.radius,
              "router": router, "goals": sum(bool(p["goal_reached"]) for p in per),
              "vv_collisions": pairs.steps, "vv_pairs": pairs.pairs, "min_separation_m": round(pairs.min_distance_m, 3),
              "collisions": sum(p["collisions"] for p in per),
              "tick_ms_p99_max": max((p["tick_ms_p99"] for p in per if p["tick_ms_p99"] is not None), default=None),
              "per_vehicle": per, "out": str(a.out)}
    if not a.json or not a.quiet:
        print("\n== demo --fleet summary ==")
        for p in per:
            print("  " + "  ".join(f"{k} {v}" for k, v in p.items()))
        print("  " + "  ".join(f"{k} {v}" for k, v in result.items() if k != "per_vehicle"))
    if a.json:
        print(json.dumps(result))
    ok = result["goals"] == len(fl) and all(c == 0 for c in codes) and pairs.steps == 0
    return 0 if ok else 1
