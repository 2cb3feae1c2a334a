"""Clear startup failures: each bad setting is said by its key and exits 2 (a configuration
problem), before any waiting for the vehicle; no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("args", "said"), [
    (["--scenario", "scenarios"], "scenarios is a directory"),
    (["--scenario", "scenarios/short.toml", "--connection", "udpin:127.0.0.1:notaport"], "connection"),
    (["--scenario", "scenarios/short.toml", "--connection", "udpin:127.0.0.1:99999"], "port 0-65535"),
    (["--scenario", "scenarios/short.toml", "--no-zenoh", "--connection", "udpin:10.255.255.1:14540"],
     "Cannot assign requested address"),
    (["--scenario", "scenarios/short.toml", "--no-zenoh", "--log", "/proc/nope/x.mcap"], "log.path: cannot write"),
    (["--scenario", "scenarios/short.toml", "--zenoh-listen", "tcp/10.255.255.1:7447",
      "--connection", "udpin:127.0.0.1:0"], "zenoh (tcp/10.255.255.1:7447)"),
])
def test_bad_settings_exit_2_naming_the_key(args: list[str], said: str, tmp_path: Path) -> None:
    if "--log" not in args:
        args = [*args, "--log", str(tmp_path / "x.mcap")]
    p = subprocess.run([sys.executable, "-m", "smpc_offboard", "run", *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2, p.stderr[-1500:]
    assert said in p.stderr and "Traceback" not in p.stderr
