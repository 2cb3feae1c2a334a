"""smpc-offboard: the command line.

    smpc-offboard run --config FILE [overrides]   fly (or --shadow / --no-arm)
    smpc-offboard plot LOG [--out DIR]            plots of a flight log
    smpc-offboard config [--config FILE]          validate a config, or list every key
"""

from __future__ import annotations

import os

# The QPs' matrices are small: one BLAS thread is faster at the tail and far more
# deterministic for a control loop than threads contending for two cores (tools.bench_solver).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from .tomlconf import ConfigError


def _run_parser(sub: Any) -> None:
    from .config import help_text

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
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="any config key")


def main(argv: list[str] | None = None) -> int:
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
    a = ap.parse_args(argv)
    logging.basicConfig(stream=sys.stdout, level=logging.INFO,
                        format="%(asctime)s smpc-offboard %(levelname)s %(message)s")
    if a.cmd == "plot":
        from .plots import plot_log

        try:
            for f in plot_log(a.log, a.out, a.scenario):
                print(f)
        except (OSError, ValueError) as e:
            print(f"smpc-offboard plot: {e}", file=sys.stderr)
            return 2
        return 0
    from .config import help_text, load_config, parse_override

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
    overrides: list[tuple[str, Any]] = []
    try:
        for kv in a.set:
            overrides.append(parse_override(kv))
        if a.scenario:
            overrides.append(("scenario", a.scenario))
        if a.connection:
            overrides.append(("link.connection", a.connection))
        if a.zenoh_listen:
            overrides.append(("zenoh.listen", a.zenoh_listen))
        if a.zenoh_config:
            overrides.append(("zenoh.config_file", a.zenoh_config))
        if a.no_zenoh:
            overrides.append(("zenoh.enabled", False))
        if a.log:
            overrides.append(("log.path", a.log))
        if a.rate:
            overrides.append(("loop.rate_hz", a.rate))
        if a.local_origin:
            try:
                xyz = [float(v) for v in a.local_origin.split(",")]
            except ValueError:
                raise ConfigError([("--local-origin", "wants X,Y,Z")]) from None
            overrides.append(("flight.local_origin_enu_m", xyz))
        cfg = load_config(a.config, overrides)
        from .daemon import Daemon, install_signal_handlers

        d = Daemon(cfg, no_arm=a.no_arm, shadow=a.shadow)
    except ConfigError as e:
        print(f"smpc-offboard: {e}", file=sys.stderr)
        return 2
    install_signal_handlers(d)
    return d.run()


if __name__ == "__main__":
    sys.exit(main())
