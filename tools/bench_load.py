"""The control loop's rate on a busy computer: the loopback demo, quiet and beside CPU-bound load.

    python -m tools.bench_load [--scenario scenarios/env1.toml] [--flights 3] [--load 1]
        [--repo PATH] [--variant LABEL=ARGS] [--base-port P] [--out DIR] [--json]

Flies the loopback demo (`python -m tools.demo`: mock PX4, obstacle publisher and daemon as
child processes) `--flights` times quiet and as many times with `--load` CPU-bound processes
beside it (busy loops at normal priority, pinned nowhere, started before the flight and
killed by pid after it). Flights go in turn: for each round, quiet then loaded, and within
each the checkouts one after the other (this one, `--repo` checkouts, `--variant`s of this
one with extra daemon arguments), so that the machine's drift (other users) touches all of
them alike. Prints per flight and as medians: the daemon's tick p50/p99 (its summary event),
how late its ticks started (p99: the wake-up and the wait for the interpreter), tick
overruns, the mock's offboard-loss failsafes, goal reached, and the scheduling the control
loop got (its loop_sched event; none from code that has none); the 1-minute load average
before each flight says how busy the machine already was. `--json`: one object.
A flight whose children did not start (a READY too late on a very busy machine) is flown
again, up to `--start-retries` times, and counted.

Each flight is `python -m tools.demo` run with that checkout as the working directory, so
that every child imports that checkout's code. Ports: a free block of five per flight, or
`--base-port P` for all (P..P+4, see tools.demo).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from smpc_offboard.contracts.events import parse_line
from tools.procs import REPO_ROOT, free_ports, free_tcp_port

BUSY_LOOP = "while True: pass"


@dataclass(frozen=True)
class Code:
    """What a flight runs: a checkout and extra daemon arguments."""

    label: str
    repo: Path
    daemon_args: tuple[str, ...] = ()


@dataclass
class FlightFigures:
    label: str
    loaded: bool
    round: int
    tick_ms_p50: float | None
    tick_ms_p99: float | None
    late_ms_p99: float | None   # how late a tick started (the wake-up, the GIL); None from code without it
    tick_overruns: int | None
    offboard_losses: int | None
    goal_reached: bool
    daemon_exit: int | None
    sched: str | None           # the loop_sched event's policy, or None
    load_avg_1min: float
    error: str = ""
    start_failures: int = 0     # tries whose children did not start (retried: they say nothing of the loop)


def free_base_port() -> int:
    """A base port P with P..P+3 free for UDP and P+4 for TCP (tools.demo's layout)."""
    for _ in range(200):
        base = free_ports(1)[0]
        if not 20000 <= base <= 60000:
            continue
        try:
            if set(free_ports(4)) & set(range(base, base + 5)):
                continue
            _bind_all(base)
        except OSError:
            continue
        return base
    return max(20000, min(free_tcp_port(), 60000))


def _bind_all(base: int) -> None:
    import socket

    socks = []
    try:
        for p in range(base, base + 4):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", p))
        t = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        socks.append(t)
        t.bind(("127.0.0.1", base + 4))
    finally:
        for s in socks:
            s.close()


@contextmanager
def cpu_load(k: int) -> Iterator[list[int]]:
    """k busy-loop processes at normal priority, pinned nowhere; killed by pid on exit."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(k)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait(10.0)


def daemon_events(stderr: str, kind: str) -> list[dict[str, Any]]:
    """The daemon's events of this kind from the demo's echo (`[smpc-offboard] EVENT {...}`)."""
    out = []
    for line in stderr.splitlines():
        if not line.startswith("[smpc-offboard] "):
            continue
        e = parse_line(line[len("[smpc-offboard] "):])
        if e is not None and e.kind == kind:
            out.append(dict(e.fields))
    return out


START_FAILED = "a child failed to start"


def fly(code: Code, scenario: str, loaded: bool, rnd: int, args: argparse.Namespace) -> FlightFigures:
    """One flight; a try whose children failed to start (a READY too late on a busy machine)
    is flown again, up to --start-retries times, and counted."""
    for tries in range(args.start_retries + 1):
        f = fly_once(code, scenario, loaded, rnd, args)
        f.start_failures = tries
        if START_FAILED not in f.error:
            break
    return f


def fly_once(code: Code, scenario: str, loaded: bool, rnd: int, args: argparse.Namespace) -> FlightFigures:
    base = args.base_port or free_base_port()
    out = args.out / f"{code.label}-{'loaded' if loaded else 'quiet'}-{rnd}"
    cmd = [sys.executable, "-m", "tools.demo", scenario, "--base-port", str(base), "--out", str(out),
           "--json", "--timeout", str(args.timeout), *(f"--daemon-arg={a}" for a in code.daemon_args)]
    load_avg = os.getloadavg()[0]
    with cpu_load(args.load if loaded else 0):
        try:
            p = subprocess.run(cmd, cwd=code.repo, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                               timeout=args.timeout + 60.0)
            stdout, stderr, err = p.stdout, p.stderr, ""
        except subprocess.TimeoutExpired as e:
            stdout, stderr = _text(e.stdout), _text(e.stderr)
            err = f"the demo ran past {args.timeout + 60:g} s"
    result: dict[str, Any] = {}
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if lines:
        result = json.loads(lines[-1])
    elif not err:
        said = [ln for ln in stderr.splitlines() if START_FAILED in ln] or stderr.strip().splitlines()
        err = "no summary from the demo: " + (said or ["(no output)"])[-1]
    summ = (daemon_events(stderr, "summary") or [{}])[-1]
    sched = daemon_events(stderr, "loop_sched")
    return FlightFigures(code.label, loaded, rnd, summ.get("tick_ms_p50"), result.get("tick_ms_p99"),
                         summ.get("late_ms_p99"),
                         result.get("tick_overruns"), result.get("offboard_losses"),
                         bool(result.get("goal_reached")), result.get("daemon_exit"),
                         sched[-1].get("policy") if sched else None, round(load_avg, 2), err)


def _text(b: bytes | str | None) -> str:
    return b.decode(errors="replace") if isinstance(b, bytes) else (b or "")


def medians(flights: Sequence[FlightFigures]) -> dict[str, dict[str, Any]]:
    """Per code and condition: median tick p50/p99, overruns and losses; goals as n/N."""
    groups: dict[str, list[FlightFigures]] = {}
    for f in flights:
        groups.setdefault(f"{f.label} {'loaded' if f.loaded else 'quiet'}", []).append(f)
    out: dict[str, dict[str, Any]] = {}
    for key, fs in groups.items():
        d: dict[str, Any] = out.setdefault(key, {})
        for name in ("tick_ms_p50", "tick_ms_p99", "late_ms_p99", "tick_overruns", "offboard_losses",
                     "load_avg_1min"):
            vals = [getattr(f, name) for f in fs if getattr(f, name) is not None]
            d[name] = round(statistics.median(vals), 3) if vals else None
        d["goals"] = f"{sum(f.goal_reached for f in fs)}/{len(fs)}"
        d["max_tick_ms_p99"] = max((f.tick_ms_p99 for f in fs if f.tick_ms_p99 is not None), default=None)
        d["offboard_losses_total"] = sum(f.offboard_losses or 0 for f in fs)
        d["start_failures"] = sum(f.start_failures for f in fs)
    return out


def _row(f: FlightFigures) -> str:
    def num(v: float | int | None, w: int) -> str:
        return f"{'-' if v is None else v:>{w}}"

    return (f"{f.label:<14} {'loaded' if f.loaded else 'quiet':<7} {f.round:>2} {num(f.tick_ms_p50, 8)} "
            f"{num(f.tick_ms_p99, 8)} {num(f.late_ms_p99, 8)} {num(f.tick_overruns, 5)} {num(f.offboard_losses, 6)} "
            f"{'yes' if f.goal_reached else 'NO':>4} {f.sched or '-':<10} {f.load_avg_1min:>5} "
            f"{f'(start failed {f.start_failures}x) ' if f.start_failures else ''}{f.error}")


def parse_codes(args: argparse.Namespace) -> list[Code]:
    codes = [Code("this", REPO_ROOT)]
    for r in args.repo:
        path = Path(r).resolve()
        if not (path / "tools" / "demo.py").is_file():
            raise SystemExit(f"--repo {r}: no tools/demo.py there")
        codes.append(Code(path.name, path))
    for v in args.variant:
        label, sep, rest = v.partition("=")
        if not sep or not label:
            raise SystemExit(f"--variant {v!r}: want LABEL=DAEMON ARGS")
        codes.append(Code(label, REPO_ROOT, tuple(shlex.split(rest))))
    return codes


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.bench_load", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/env1.toml", help="relative to each checkout")
    ap.add_argument("--flights", "-n", type=int, default=3, help="flights per code and condition")
    ap.add_argument("--load", "-k", type=int, default=1, help="CPU-bound processes beside the loaded flights")
    ap.add_argument("--repo", action="append", default=[], help="another checkout to fly in turn")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL=ARGS",
                    help="this checkout with extra daemon arguments, e.g. 'rt-off=--set loop.realtime=off'")
    ap.add_argument("--no-quiet", action="store_true", help="loaded flights only")
    ap.add_argument("--base-port", type=int, help="ports P..P+4 for every flight (default: free ones)")
    ap.add_argument("--out", type=Path, help="flight logs (default: a temporary directory)")
    ap.add_argument("--timeout", type=float, default=240.0, help="per flight")
    ap.add_argument("--start-retries", type=int, default=2,
                    help="fly again when a child failed to start (counted in start_failures)")
    ap.add_argument("--json", action="store_true", help="one JSON object, last")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.flights < 1 or args.load < 0:
        raise SystemExit("--flights >= 1 and --load >= 0")
    codes = parse_codes(args)
    with tempfile.TemporaryDirectory(prefix="bench_load-") as tmp:
        args.out = (args.out or Path(tmp)).resolve()
        flights: list[FlightFigures] = []
        print(f"{'code':<14} {'load':<7} {'#':>2} {'tick p50':>8} {'tick p99':>8} {'late p99':>8} {'over':>5} "
              f"{'losses':>6} {'goal':>4} {'sched':<10} {'ldavg':>5}", file=sys.stderr)
        for rnd in range(args.flights):
            for loaded in ((True,) if args.no_quiet else (False, True)):
                for code in codes:
                    f = fly(code, args.scenario, loaded, rnd, args)
                    flights.append(f)
                    print(_row(f), file=sys.stderr, flush=True)
    med = medians(flights)
    print("\nmedians (tick ms, overruns, offboard losses per flight; CPU-bound processes beside the loaded: "
          f"{args.load}):", file=sys.stderr)
    for key, d in med.items():
        print(f"  {key:<22} " + ", ".join(f"{k} {v}" for k, v in d.items()), file=sys.stderr)
    if args.json:
        print(json.dumps({"scenario": args.scenario, "flights_each": args.flights, "load_processes": args.load,
                          "cpus": os.cpu_count(), "flights": [asdict(f) for f in flights], "medians": med}))
    return 0 if all(not f.error for f in flights) else 1


if __name__ == "__main__":
    sys.exit(main())
