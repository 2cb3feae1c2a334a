"""A stand-in for rmw_zenohd, the ROS 2 router: a Zenoh session in router mode.

    python -m tools.ros2_router [--listen tcp/127.0.0.1:7447]

rmw_zenohd is a Zenoh router with ROS 2's defaults (it ships with rmw_zenoh, not on PyPI);
a Python session opened as a router routes between the clients and peers connected to it
the same way. Multicast scouting off (loopback only). Prints a READY line; exits on SIGINT or
SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh

from smpc_offboard.contracts.events import ready_line


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.ros2_router", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447", help="the router's endpoint (rmw_zenohd: 7447)")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([a.listen]))
    c.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        session = zenoh.open(c)
    except zenoh.ZError as e:
        print(f"ros2-router: cannot listen on {a.listen}: {e}", file=sys.stderr)
        return 1
    print(ready_line("ros2-router", listen=a.listen, zid=str(session.info.zid())), flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
