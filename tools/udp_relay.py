"""A UDP relay with faults, between a vehicle (or the mock) and the daemon: the link-fault bench.

    python -m tools.udp_relay --listen PORT --daemon HOST:PORT [--seed N] [--loss P] [--dup P]
        [--reorder P] [--reorder-delay S] [--delay S] [--gap START:SECONDS] [--signal-gap S]

The vehicle sends to --listen (the mock's --offboard-remote-port); the relay forwards each
datagram to the daemon from a port of its own and the daemon's replies back to the vehicle's
address. Faults, seeded:
- `--loss P`: each datagram, either way, is dropped with probability P;
- `--dup P`: ... sent twice;
- `--reorder P`: ... held back by --reorder-delay (30 ms) so that later ones overtake it;
- `--delay S`: every datagram is delivered S late;
- `--gap START:SECONDS`: telemetry (vehicle -> daemon) is dropped for SECONDS from START
  after the relay started (repeatable); SIGUSR1 starts a gap of --signal-gap seconds now
  (a test starts it when the vehicle is where it wants).
Prints a READY line (its ports) and, at SIGTERM/SIGINT, a `relay.exit` EVENT with what it did.
"""

from __future__ import annotations

import argparse
import heapq
import random
import select
import signal
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

from smpc_offboard.contracts.events import kind, ready_line
from tools.procs import start_seconds

RELAY_EXIT = kind("relay.exit",
                  "relay: up {up} down {down} dropped {dropped} gap {gap} dup {dup} reordered {reordered}")
RELAY_GAP = kind("relay.gap", "relay: telemetry gap of {seconds:g} s from now")


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"wants HOST:PORT, got {text!r}") from None
    if not 0 < p < 65536:
        raise argparse.ArgumentTypeError(f"port {p} out of range")
    return host or "127.0.0.1", p


def _prob(text: str) -> float:
    p = float(text)
    if not 0.0 <= p <= 1.0:
        raise argparse.ArgumentTypeError(f"a probability in [0, 1], got {text}")
    return p


@dataclass
class Faults:
    """What happens to each datagram: pure (a seeded generator, times passed in)."""

    loss: float = 0.0
    dup: float = 0.0
    reorder: float = 0.0
    reorder_delay_s: float = 0.03
    delay_s: float = 0.0
    gaps: list[tuple[float, float]] = field(default_factory=list)   # (start, end) since the start, telemetry
    seed: int = 0
    counts: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def in_gap(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.gaps)

    def deliveries(self, t: float, upstream: bool) -> list[float]:
        """Delivery times of one datagram arriving at t (empty: dropped). upstream: from the
        vehicle to the daemon (telemetry)."""
        if upstream and self.in_gap(t):
            self.counts["gap"] += 1
            return []
        if self.rng.random() < self.loss:
            self.counts["dropped"] += 1
            return []
        at = t + self.delay_s
        if self.rng.random() < self.reorder:
            at += self.reorder_delay_s
            self.counts["reordered"] += 1
        out = [at]
        if self.rng.random() < self.dup:
            out.append(at)
            self.counts["dup"] += 1
        return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.udp_relay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", type=int, required=True, help="port the vehicle sends to")
    ap.add_argument("--bind", default="127.0.0.1")
    ap.add_argument("--daemon", type=_hostport, required=True, help="HOST:PORT of the daemon's udpin")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--loss", type=_prob, default=0.0)
    ap.add_argument("--dup", type=_prob, default=0.0)
    ap.add_argument("--reorder", type=_prob, default=0.0)
    ap.add_argument("--reorder-delay", type=float, default=0.03)
    ap.add_argument("--delay", type=float, default=0.0)
    ap.add_argument("--gap", type=start_seconds, action="append", default=[], help="START:SECONDS of no telemetry")
    ap.add_argument("--signal-gap", type=float, default=0.5, help="SIGUSR1 starts a telemetry gap this long")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    faults = Faults(a.loss, a.dup, a.reorder, a.reorder_delay, a.delay, [(s, s + d) for s, d in a.gap], a.seed)
    try:
        vside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vside.bind((a.bind, a.listen))
        dside = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        dside.bind((a.bind, 0))
    except OSError as e:
        print(f"udp-relay: cannot bind {a.bind}:{a.listen}: {e.strerror or e}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    running = True

    def stop(_s: int, _f: object) -> None:
        nonlocal running
        running = False

    def gap_now(_s: int, _f: object) -> None:
        t = time.monotonic() - t0
        faults.gaps.append((t, t + a.signal_gap))
        print(RELAY_GAP(time.time(), seconds=a.signal_gap).line(), flush=True)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGUSR1, gap_now)
    print(ready_line("udp-relay", listen=vside.getsockname()[1], daemon=f"{a.daemon[0]}:{a.daemon[1]}",
                     upstream_port=dside.getsockname()[1]), flush=True)
    vehicle: tuple[str, int] | None = None
    queue: list[tuple[float, int, bytes, bool]] = []   # (when, order, data, upstream)
    order = 0
    try:
        while running:
            wait = 0.05 if not queue else max(0.0, min(0.05, queue[0][0] - (time.monotonic() - t0)))
            try:
                ready, _, _ = select.select([vside, dside], [], [], wait)
            except InterruptedError:
                continue
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                up = s is vside
                if up:
                    vehicle = addr
                faults.counts["up" if up else "down"] += 1
                for when in faults.deliveries(time.monotonic() - t0, up):
                    heapq.heappush(queue, (when, order, data, up))
                    order += 1
            now = time.monotonic() - t0
            while queue and queue[0][0] <= now:
                _, _, data, up = heapq.heappop(queue)
                try:
                    if up:
                        dside.sendto(data, a.daemon)
                    elif vehicle is not None:
                        vside.sendto(data, vehicle)
                except OSError:
                    faults.counts["send_error"] += 1
    finally:
        c = faults.counts
        print(RELAY_EXIT(time.time(), up=c["up"], down=c["down"], dropped=c["dropped"], gap=c["gap"], dup=c["dup"],
                         reordered=c["reordered"]).line(), flush=True)
        vside.close()
        dside.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
