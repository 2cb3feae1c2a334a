"""The ROS 2 bridge's decode cost, and a flood to load a flying daemon's bridge with.

    python -m tools.ros2_bench decode [--messages 2000] [--detections 10] [--repeats 5] [--seed 1]
    python -m tools.ros2_bench flood --router tcp/127.0.0.1:7447 [--rate 2000] [--duration 0]

`decode` prints, per Detection3DArray of N detections (seeded, in the world frame), the CPU
time (process_time: one core's work, whatever else the machine runs) and the wall time of
  cdr     rosbags' deserialize_cdr alone,
  decode  the codec: CDR -> the project's Detections in the world (what the issue's
          ">= 2,000 messages/s" is about),
  ingest  the bridge's whole input path: decode, then each detection through the obstacle
          feed as a native one goes (wire, plausibility, tracker),
and, as the peer in the same run, `native`: the same detections as native JSON payloads
through the same feed. Figures: median over the repeats of messages per second, and the p99
of one message's wall time. Timing on a shared machine is indicative.
`flood` publishes, as a node of its own, Detection3DArray messages of 10 detections far
outside any world (decoded and checked by the daemon, then refused as implausible) at --rate
per second, until stopped.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from smpc_offboard.contracts import wire
from smpc_offboard.contracts.events import kind, ready_line
from smpc_offboard.core.tracking.tracker import ObstacleTracker, TrackerConfig
from smpc_offboard.io.ros2 import codec
from smpc_offboard.io.ros2 import schema as sm
from smpc_offboard.io.ros2.bridge import Ros2Bridge
from smpc_offboard.io.ros2.config import Ros2Config
from smpc_offboard.io.ros2.node import Ros2Node
from smpc_offboard.io.ros2.schema import Schema
from smpc_offboard.io.zenoh_feed import ObstacleFeed
from tools.procs import stop_on_signals
from tools.ros2_publisher import ArrayWriter

FLOOD_EXIT = kind("ros2_flood.exit", "exit t={elapsed_s:.1f}s sent={sent} ({rate_hz:.0f}/s)")


def arrays(sch: Schema, n: int, k: int, seed: int, stamp: float, far: bool = False,
           dt_s: float = 0.01) -> list[bytes]:
    """n Detection3DArray payloads of k detections each (ids o0..o{k-1}, message i stamped
    stamp + i dt), seeded."""
    rng = np.random.default_rng(seed)
    w = ArrayWriter(sch, "map", (0.0, 0.0, 0.0), 0.0, 20.0)
    out = []
    for i in range(n):
        dets = []
        for j in range(k):
            pos = rng.uniform(-40.0, 40.0, 2) + (1e4 if far else 0.0)
            dets.append((f"o{j}", stamp + i * dt_s, pos, 2.0 + j * 0.1, np.diag(rng.uniform(0.01, 0.2, 2))))
        out.append(sch.serialize(w.message(stamp + i * dt_s, dets), sm.DETECTION3D_ARRAY))
    return out


def _time(fn: Callable[[bytes], Any], payloads: list[bytes]) -> tuple[float, float, float]:
    """(messages/s of CPU, messages/s of wall, p99 ms of one message's wall time)."""
    per = np.empty(len(payloads))
    c0, w0 = time.process_time(), time.perf_counter()
    for i, p in enumerate(payloads):
        t = time.perf_counter()
        fn(p)
        per[i] = time.perf_counter() - t
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return len(payloads) / cpu, len(payloads) / wall, float(np.percentile(per, 99)) * 1e3


def decode_bench(a: argparse.Namespace) -> int:
    sch = Schema(a.distribution)
    stamp = time.time() - a.messages * 0.01   # the last message stamped now: all within the feed's window
    payloads = arrays(sch, a.messages, a.detections, a.seed, stamp)
    frames = codec.FrameMap("map")
    natives = [[(f"smpc/obstacles/{d.obstacle_id}/detection", wire.encode_detection(d))
                for d in codec.detections_from_array(sch, p, frames, "inscribed") if not isinstance(d, codec.Rejected)]
               for p in payloads]

    def fresh_feed() -> ObstacleFeed:
        # no session (handle() only); the clock held at the last stamp, however long the run takes
        return ObstacleFeed(None, ObstacleTracker(TrackerConfig()), wall_clock=lambda: stamp + a.messages * 0.01)  # type: ignore[arg-type]

    results: dict[str, list[tuple[float, float, float]]] = {"cdr": [], "decode": [], "ingest": [], "native": []}
    for _ in range(a.repeats):
        results["cdr"].append(_time(lambda p: sch.deserialize(p, sm.DETECTION3D_ARRAY), payloads))
        results["decode"].append(_time(lambda p: codec.detections_from_array(sch, p, frames, "inscribed"), payloads))
        bridge = Ros2Bridge(Ros2Config(footprint="inscribed"), fresh_feed())
        results["ingest"].append(_time(bridge.handle_detections, payloads))
        assert bridge.stats.accepted == a.messages * a.detections, bridge.stats_dict()  # every one went in
        feed = fresh_feed()
        it = iter(natives)

        def native(_p: bytes, feed: ObstacleFeed = feed, it: Any = it) -> None:
            for key, n in next(it):
                feed.handle(key, n)
        results["native"].append(_time(native, payloads))
    print(f"ros2_bench decode: {a.messages} Detection3DArray x {a.detections} detections, {a.repeats} repeats, "
          f"{len(payloads[0])} bytes each ({a.distribution}; indicative: a shared machine)")
    print(f"{'path':>8} {'msgs/s cpu':>11} {'msgs/s wall':>12} {'p99 ms':>8} {'x native cpu':>13}")
    native_cpu = float(np.median([r[0] for r in results["native"]]))
    for name, rs in results.items():
        cpu, wall, p99 = (float(np.median([r[i] for r in rs])) for i in range(3))
        print(f"{name:>8} {cpu:11.0f} {wall:12.0f} {p99:8.3f} {cpu / native_cpu:13.2f}")
    return 0


def flood(a: argparse.Namespace) -> int:
    stop = stop_on_signals()
    sch = Schema(a.distribution)
    node = Ros2Node(Ros2Config(router=a.router, node_name="detection_flood", connect_timeout_s=60.0,
                               distribution=a.distribution), sch)
    try:
        node.open()
    except ConnectionError as e:
        print(f"ros2-flood: {e}", file=sys.stderr)
        return 1
    pub = node.publisher(a.topic, sm.DETECTION3D_ARRAY)
    payloads = arrays(sch, 16, 10, a.seed, time.time(), far=True)
    print(ready_line("ros2-flood", rate_hz=f"{a.rate:g}", topic=node.topic(a.topic), key=pub.key), flush=True)
    t0 = time.monotonic()
    sent = 0
    while not stop.is_set() and not (a.duration and time.monotonic() - t0 >= a.duration):
        due = int((time.monotonic() - t0) * a.rate)
        while sent < due:
            pub.put(payloads[sent % len(payloads)])
            sent += 1
        time.sleep(0.001)
    t = time.monotonic() - t0
    print(FLOOD_EXIT(time.time(), elapsed_s=t, sent=sent, rate_hz=sent / max(t, 1e-9)).line(), flush=True)
    node.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.ros2_bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("decode")
    d.add_argument("--messages", type=int, default=2000)
    d.add_argument("--detections", type=int, default=10)
    d.add_argument("--repeats", type=int, default=5)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--distribution", default="jazzy")
    f = sub.add_parser("flood")
    f.add_argument("--router", default="tcp/127.0.0.1:7447")
    f.add_argument("--topic", default="/detections")
    f.add_argument("--rate", type=float, default=2000.0)
    f.add_argument("--duration", type=float, default=0.0)
    f.add_argument("--seed", type=int, default=1)
    f.add_argument("--distribution", default="jazzy")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    return decode_bench(a) if a.cmd == "decode" else flood(a)


if __name__ == "__main__":
    sys.exit(main())
