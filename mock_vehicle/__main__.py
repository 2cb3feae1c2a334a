"""mock-vehicle: a PX4 SITL stand-in on real MAVLink/UDP, real time.

    mock-vehicle --scenario scenarios/env1.toml [--instance I] [--rate HZ] [--seed N] [--wind]
                 [--origin-at-start] [--truth-log PATH] [--offboard-local-port P] ...

Prints `READY mock-vehicle ...` once listening; logs mode changes, arming and failsafes;
exits cleanly on SIGINT and SIGTERM.
"""

from __future__ import annotations

import argparse
import csv
import logging
import selectors
import signal
import sys
import time
from pathlib import Path
from typing import TextIO

from smpc_offboard.contracts.events import Event, ready_line
from smpc_offboard.contracts.scenario import Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError

from . import events as mev
from . import kernels
from .autopilot import Autopilot
from .endpoint import Endpoint, UdpLink
from .mavlink_io import SigningKeyError, load_signing_key, signing_counts
from .px4_tables import Mode

TRUTH_HEADER = ["t_unix_s", "x_enu_m", "y_enu_m", "z_enu_m", "vx_enu_m_s", "vy_enu_m_s", "vz_enu_m_s",
                "qw", "qx", "qy", "qz", "p_rad_s", "q_rad_s", "r_rad_s", "f1_n", "f2_n", "f3_n", "f4_n",
                "mode", "armed"]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mock-vehicle", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", required=True, help="scenario TOML (its [vehicle] is the true airframe)")
    ap.add_argument("--instance", type=int, default=0, help="multi-vehicle SITL instance: ports +i, sysid 1+i")
    ap.add_argument("--rate", type=float, default=250.0, help="autopilot and plant rate, Hz (>= 250)")
    ap.add_argument("--seed", type=int, default=0, help="seed of gusts and sensor noise")
    ap.add_argument("--wind", action="store_true", help="Dryden gusts (the scenario's [wind], or its defaults)")
    ap.add_argument("--sensor-noise", action="store_true", help="noise on the reported state")
    ap.add_argument("--origin-at-start", action="store_true",
                    help="LOCAL_POSITION_NED origin at the start position, as PX4 at boot")
    ap.add_argument("--truth-log", type=Path, help="CSV of the true state at 50 Hz, world ENU")
    ap.add_argument("--truth-rate", type=float, default=50.0)
    ap.add_argument("--bind", default="127.0.0.1", help="address the links bind")
    ap.add_argument("--offboard-local-port", type=int, help="default 14580 + instance")
    ap.add_argument("--offboard-remote-port", type=int, help="default 14540 + instance")
    ap.add_argument("--gcs-local-port", type=int, help="default 18570 + instance")
    ap.add_argument("--gcs-remote-port", type=int, help="default 14550 + instance")
    ap.add_argument("--remote-host", default="127.0.0.1")
    ap.add_argument("--sysid", type=int, help="default 1 + instance")
    ap.add_argument("--legacy-offboard-reject", action="store_true",
                    help="answer TEMPORARILY_REJECTED to OFFBOARD without a stream (older PX4)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set an autopilot parameter at start (e.g. COM_OBL_RC_ACT=5)")
    ap.add_argument("--refuse-mode", action="append", default=[], metavar="MODE",
                    help="fault injection: answer DENIED to a switch to this PX4 mode (e.g. OFFBOARD)")
    ap.add_argument("--telemetry-gap", action="append", default=[], metavar="START:SECONDS",
                    help="fault injection: send nothing from START s (autopilot time) for SECONDS")
    ap.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: run)")
    ap.add_argument("--signing-key", metavar="FILE",
                    help="MAVLink 2 signing: the 32-byte secret as 64 hex characters; unsigned commands and "
                         "setpoints are then ignored and counted")
    return ap


class TruthLog:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fh: TextIO = path.open("w", newline="")
        self.w = csv.writer(self.fh)
        self.w.writerow(TRUTH_HEADER)

    def write(self, t_unix: float, ap: Autopilot) -> None:
        s = ap.true_state
        self.w.writerow([f"{t_unix:.4f}", *(f"{v:.4f}" for v in s.pos_enu_m), *(f"{v:.4f}" for v in s.vel_enu_m_s),
                         *(f"{v:.6f}" for v in s.q_enu_flu), *(f"{v:.5f}" for v in s.rates_flu_rad_s),
                         *(f"{v:.4f}" for v in s.rotor_thrust_n), ap.mode.px4_name, int(ap.armed)])

    def close(self) -> None:
        self.fh.close()


class UsageError(Exception):
    """A flag the mock cannot use: printed as `mock-vehicle: ...`, exit status 2."""


def _autopilot(args: argparse.Namespace, sc: Scenario, sysid: int) -> Autopilot:
    if args.rate < 250.0:
        raise UsageError("--rate must be >= 250 Hz")
    ap = Autopilot(sc, seed=args.seed, sysid=sysid, rate_hz=args.rate, wind=args.wind,
                   sensor_noise=args.sensor_noise, origin_at_start=args.origin_at_start,
                   legacy_offboard_reject=args.legacy_offboard_reject)
    known = {m.px4_name for m in Mode}
    for name in args.refuse_mode:
        if name not in known:
            raise UsageError(f"--refuse-mode {name!r}: one of {', '.join(sorted(known))}")
    ap.refused_modes = set(args.refuse_mode)
    for kv in args.param:
        name, _, value = kv.partition("=")
        if name not in ap.params:
            raise UsageError(f"unknown parameter {name!r}")
        ap.params[name] = float(value)
    return ap


def _links(args: argparse.Namespace, sysid: int) -> list[UdpLink]:
    """The offboard and ground-station links, at PX4 SITL's ports for the instance unless told."""
    key = None
    if args.signing_key:
        try:
            key = load_signing_key(args.signing_key)
        except SigningKeyError as e:
            raise UsageError(f"--signing-key {e}") from None
    i = args.instance
    off_local = args.offboard_local_port if args.offboard_local_port is not None else 14580 + i
    gcs_local = args.gcs_local_port if args.gcs_local_port is not None else 18570 + i
    return [UdpLink("offboard", off_local, (args.remote_host, args.offboard_remote_port or 14540 + i), sysid,
                    bind_host=args.bind, signing_key=key),
            UdpLink("gcs", gcs_local, (args.remote_host, args.gcs_remote_port or 14550 + i), sysid,
                    bind_host=args.bind, signing_key=key)]


def _telemetry_gaps(args: argparse.Namespace) -> list[tuple[float, float]]:
    gaps = []
    for gap in args.telemetry_gap:
        try:
            s0, d0 = (float(v) for v in gap.split(":"))
        except ValueError:
            raise UsageError(f"--telemetry-gap wants START:SECONDS, got {gap!r}") from None
        gaps.append((s0, d0))
    return gaps


class StopSignal:
    """SIGINT and SIGTERM ask the loop to stop (installed before READY: a signal that follows
    READY at once must still end the process cleanly)."""

    def __init__(self) -> None:
        self.asked = False
        signal.signal(signal.SIGINT, self._ask)
        signal.signal(signal.SIGTERM, self._ask)

    def _ask(self, _signum: int, _frame: object) -> None:
        self.asked = True


def _run(ap: Autopilot, ep: Endpoint, args: argparse.Namespace, truth: TruthLog | None, stop: StopSignal) -> int:
    """Step the vehicle in real time until a stop signal or --duration; the number of times
    it fell so far behind that it skipped ahead."""
    sel = selectors.DefaultSelector()
    for ln in ep.links:
        sel.register(ln.fileno(), selectors.EVENT_READ)
    dt = ap.dt
    t0 = time.monotonic()
    wall0 = time.time()
    steps = 0
    truth_every = max(1, int(round(args.rate / args.truth_rate)))
    lag_events = 0
    while not stop.asked:
        now = time.monotonic()
        due = int((now - t0) / dt) + 1 - steps
        if due > 0:
            if due > 50:  # fell far behind (machine stalled): skip ahead rather than spiral
                lag_events += 1
                steps += due - 1
                due = 1
            for _ in range(due):
                ep.poll()
                ap.step()
                steps += 1
                ep.tick()
                if truth and steps % truth_every == 0:
                    truth.write(wall0 + (time.monotonic() - t0), ap)
            if args.duration and steps * dt >= args.duration:
                break
            continue
        timeout = t0 + steps * dt - now
        if timeout > 0:
            sel.select(timeout)
        ep.poll()
    return lag_events


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # people read stderr; stdout carries the READY and EVENT lines for programs (design.md)
    logging.basicConfig(stream=sys.stderr, level=logging.INFO,
                        format="%(asctime)s mock-vehicle %(levelname)s %(message)s")
    log = logging.getLogger("mock_vehicle")

    def emit(e: Event) -> None:
        log.log(e.level, "t=%.3f %s", e.t, e.text)
        print(e.line(), flush=True)

    sysid = args.sysid if args.sysid is not None else 1 + args.instance
    try:
        sc = load_scenario(args.scenario)
        ap = _autopilot(args, sc, sysid)
        links = _links(args, sysid)
        gaps = _telemetry_gaps(args)
    except (ConfigError, UsageError) as e:
        print(f"mock-vehicle: {e}", file=sys.stderr)
        return 2
    ap.listeners.append(emit)
    kernels.warm_up()  # before READY: the first real-time step must not wait for the compiler
    ep = Endpoint(ap, links)
    ep.telemetry_gaps.extend(gaps)
    try:
        ep.open()
    except OSError as e:
        print(f"mock-vehicle: cannot bind: {e}", file=sys.stderr)
        return 1
    truth = TruthLog(args.truth_log) if args.truth_log else None
    stop = StopSignal()
    off, gcs = links
    signing = off.mav.signing.secret_key is not None
    print(ready_line("mock-vehicle", sysid=sysid, offboard_local=off.local_port,
                     offboard_remote=f"{off.default_remote[0]}:{off.default_remote[1]}", gcs_local=gcs.local_port,
                     gcs_remote=f"{gcs.default_remote[0]}:{gcs.default_remote[1]}", rate_hz=f"{args.rate:g}",
                     scenario=sc.name, signing="on" if signing else "off"), flush=True)
    lag_events = _run(ap, ep, args, truth, stop)
    ep.close()
    if truth:
        truth.close()
    st = {ln.name: vars(ln.stats) for ln in links}
    emit(mev.EXIT(ap.t, sim_t=ap.t, setpoints=ep.setpoints_received, lag_events=lag_events,
                  links={k: {kk: v for kk, v in s.items() if kk != "by_type"} for k, s in st.items()},
                  ignored=dict(ep.ignored), by_type={k: dict(s["by_type"]) for k, s in st.items()},
                  failsafes=ap.counters.failsafes, armed=ap.armed, mode=ap.mode.px4_name,
                  max_setpoint_gap_s=round(ap.counters.max_setpoint_gap_s, 4),
                  signing={ln.name: signing_counts(ln.mav) for ln in links} if signing else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
