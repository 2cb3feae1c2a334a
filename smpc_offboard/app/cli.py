"""smpc-offboard: the command line.

    smpc-offboard run --config FILE [overrides]   fly (or --shadow / --no-arm)
    smpc-offboard plot LOG [--out DIR]            plots of a flight log
    smpc-offboard config [--config FILE]          validate a config, or list every key
"""

from __future__ import annotations

from smpc_offboard.app.numeric_env import pin_numerics

pin_numerics()  # before numpy: one BLAS thread (a control loop's); the machine's own kernels

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Any

from smpc_offboard.contracts.tomlconf import ConfigError


def _run_parser(sub: Any) -> None:
    from smpc_offboard.app.config import help_text

    p = sub.add_parser("run", help="fly the mission", formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Fly a mission with the SMPC. Every config key (TOML) is listed below and can "
                                   "be overridden with --set KEY=VALUE.\n\n" + help_text())
    p.add_argument("--config", type=Path, help="daemon TOML (see config/example.toml)")
    p.add_argument("--scenario", help="scenario TOML to take the mission and environment from")
    p.add_argument("--connection", help="MAVLink connection string (default udpin:127.0.0.1:14540)")
    p.add_argument("--zenoh-listen", help="endpoint the daemon's zenoh peer listens on (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", help="zenoh JSON5 config file (replaces the default)")
    p.add_argument("--no-zenoh", action="store_true", help="no obstacle feed and no outputs")
    p.add_argument("--log", help="MCAP flight log path")
    p.add_argument("--rate", type=float, help="control rate, Hz")
    p.add_argument("--local-origin", help="X,Y,Z: the vehicle's local origin in the world (ENU, m)")
    p.add_argument("--no-arm", action="store_true", help="a pilot arms and switches to OFFBOARD")
    p.add_argument("--shadow", action="store_true", help="compute, log and publish; send nothing")
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="HOST:PORT",
                   help="serve the flight live to Foxglove (WebSocket; default 127.0.0.1:8765)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: the 32-byte secret as 64 hex characters (link.signing_key_file)")
    p.add_argument("--instance", type=int, metavar="I",
                   help="PX4 multi-vehicle SITL instance I: connection udpin:127.0.0.1:(14540+I), the vehicle's "
                        "and our system id 1+I, vehicle id 1+I (each overridden by its own flag or key)")
    p.add_argument("--vehicle-id", help="this vehicle's id on zenoh: <prefix>/vehicles/<id>/... (zenoh.vehicle_id; "
                                        "default the MAVLink system id)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key")


# options whose value may start with a minus sign (a coordinate list): argparse would take
# `--local-origin -45,25,0` for two options
NEGATIVE_VALUE_OPTIONS = frozenset({"--local-origin"})


def join_negative_values(argv: list[str], options: frozenset[str] = NEGATIVE_VALUE_OPTIONS) -> list[str]:
    """`--opt -45,25,0` -> `--opt=-45,25,0` for the options that take such values."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in options and i + 1 < len(argv) and re.match(r"^-[\d.]", argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="smpc-offboard", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    _run_parser(sub)
    pp = sub.add_parser("plot", help="plots of a flight log")
    pp.add_argument("log", type=Path)
    pp.add_argument("--out", type=Path, help="directory (default: next to the log)")
    pp.add_argument("--scenario", help="scenario TOML for the obstacles' nominal positions")
    pc = sub.add_parser("config", help="validate a config file, or list every key")
    pc.add_argument("--config", type=Path)
    return ap


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(join_negative_values(list(sys.argv[1:] if argv is None else argv)))


def run_overrides(a: argparse.Namespace) -> list[tuple[str, Any]]:
    """The config overrides that `run`'s flags stand for (ConfigError on a bad value)."""
    from smpc_offboard.contracts.tomlconf import parse_override

    overrides: list[tuple[str, Any]] = _instance_overrides(a)
    for kv in a.set:
        overrides.append(parse_override(kv))
    if a.scenario:
        overrides.append(("scenario", a.scenario))
    if a.connection:
        overrides.append(("link.connection", a.connection))
    if a.vehicle_id:
        overrides.append(("zenoh.vehicle_id", a.vehicle_id))
    if a.zenoh_listen:
        overrides.append(("zenoh.listen", a.zenoh_listen))
    if a.zenoh_config:
        overrides.append(("zenoh.config_file", a.zenoh_config))
    if a.no_zenoh:
        overrides.append(("zenoh.enabled", False))
    if a.log:
        overrides.append(("log.path", a.log))
    if a.foxglove:
        host, sep, port = a.foxglove.rpartition(":")
        if not sep or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError([("--foxglove", f"wants HOST:PORT, got {a.foxglove!r}")])
        overrides.append(("viz.foxglove", a.foxglove))
    if a.rate is not None:
        overrides.append(("loop.rate_hz", a.rate))
    if a.signing_key:
        overrides.append(("link.signing_key_file", a.signing_key))
    if a.local_origin:
        try:
            xyz = [float(v) for v in a.local_origin.split(",")]
        except ValueError:
            raise ConfigError([("--local-origin", f"wants X,Y,Z (three numbers), got {a.local_origin!r}")]) from None
        if len(xyz) != 3:
            raise ConfigError([("--local-origin", f"wants X,Y,Z (three numbers), got {a.local_origin!r}")])
        overrides.append(("flight.local_origin_enu_m", xyz))
    return overrides


PX4_OFFBOARD_PORT = 14540   # PX4 SITL instance i sends its offboard (API) link to 14540 + i


def _instance_overrides(a: argparse.Namespace) -> list[tuple[str, Any]]:
    """PX4's multi-vehicle conventions for --instance I (before every other flag and --set,
    which override them): offboard port 14540 + I, system id 1 + I (the vehicle's and ours)."""
    i = a.instance
    if i is None:
        return []
    if not 0 <= i <= 254:
        raise ConfigError([("--instance", f"wants 0..254 (system id 1 + I), got {i}")])
    return [("link.connection", f"udpin:127.0.0.1:{PX4_OFFBOARD_PORT + i}"), ("link.target_system", 1 + i),
            ("link.source_system", 1 + i), ("zenoh.vehicle_id", str(1 + i))]


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    # people read stderr; stdout carries the READY and EVENT lines for programs (design.md)
    logging.basicConfig(stream=sys.stderr, level=logging.INFO,
                        format="%(asctime)s smpc-offboard %(levelname)s %(message)s")
    if a.cmd == "plot":
        from smpc_offboard.io.plots import plot_log

        try:
            for f in plot_log(a.log, a.out, a.scenario):
                print(f)
        except (OSError, ValueError) as e:
            print(f"smpc-offboard plot: {e}", file=sys.stderr)
            return 2
        return 0
    from smpc_offboard.app.config import help_text, load_config

    if a.cmd == "config":
        if a.config is None:
            print(help_text())
            return 0
        try:
            load_config(a.config)
        except ConfigError as e:
            print(f"smpc-offboard: {e}", file=sys.stderr)
            return 2
        print(f"{a.config}: valid")
        return 0
    try:
        overrides = run_overrides(a)
        cfg = load_config(a.config, overrides)
        from smpc_offboard.app.daemon import Daemon, install_signal_handlers

        logging.getLogger().setLevel(cfg.log.level.upper())
        d = Daemon(cfg, no_arm=a.no_arm, shadow=a.shadow)
    except ConfigError as e:
        print(f"smpc-offboard: {e}", file=sys.stderr)
        return 2
    install_signal_handlers(d)
    return d.run()


if __name__ == "__main__":
    sys.exit(main())
