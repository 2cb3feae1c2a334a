"""Every command line the README shows runs as typed: its arguments parse with the program's
own parser (and a daemon `run` line also builds its configuration), so a documented command
can never fail on its own syntax (`--local-origin -45,25,0` once did)."""

from __future__ import annotations

import importlib
import re
import shlex
from pathlib import Path
from typing import Any

import pytest

from smpc_offboard.app import cli
from smpc_offboard.app.config import load_config

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _sh_lines() -> list[str]:
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", README, re.S):
        for line in block.splitlines():
            line = re.split(r"\s+#\s", line, maxsplit=1)[0].strip()
            if line:
                lines.append(line)
    return lines


def _inline() -> list[str]:
    spans = re.findall(r"`((?:smpc-offboard|mock-vehicle|python -m [\w.]+) [^`]*)`", README)
    return [s for s in spans if "[" not in s and "..." not in s and "|" not in s]


SH = _sh_lines()
INLINE = _inline()


def _parser_and_argv(line: str) -> tuple[Any, list[str], bool]:
    """(the program's parser, its arguments, whether it is the daemon's CLI)."""
    words = shlex.split(line)
    if words[0] == "make":
        target = words[1]
        assert re.search(rf"^{re.escape(target)}:", (ROOT / "Makefile").read_text(), re.M), f"no make target {target}"
        args = [w.split("=", 1)[1] for w in words[2:] if w.startswith("ARGS=")]
        if target == "demo":
            return importlib.import_module("tools.demo").build_parser(), shlex.split(args[0]) if args else [], False
        return None, [], False
    if words[0] == "smpc-offboard" or words[:3] == ["python", "-m", "smpc_offboard"]:
        return cli.build_parser(), words[1:] if words[0] == "smpc-offboard" else words[3:], True
    if words[0] == "mock-vehicle" or words[:3] == ["python", "-m", "mock_vehicle"]:
        argv = words[1:] if words[0] == "mock-vehicle" else words[3:]
        return importlib.import_module("mock_vehicle.__main__").build_parser(), argv, False
    if words[:2] == ["python", "-m"] and words[2].startswith("tools."):
        return importlib.import_module(words[2]).build_parser(), words[3:], False
    raise AssertionError(f"a README command of an unknown program: {line!r}")


def test_the_readme_shows_commands() -> None:
    assert len(SH) >= 15 and len(INLINE) >= 5
    assert any("--local-origin -45,25,0" in line for line in SH + INLINE)


@pytest.mark.parametrize("line", SH + INLINE)
def test_documented_command_parses(line: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    parser, argv, daemon = _parser_and_argv(line)
    if parser is None:
        return
    if daemon:
        argv = cli.join_negative_values(argv)
    try:
        a = parser.parse_args(argv)
    except SystemExit as e:  # --help prints and exits 0; anything else is a parse error
        assert e.code == 0, f"{line!r} does not parse"
        return
    if daemon and a.cmd == "run" and line in SH:
        cfg = load_config(a.config, cli.run_overrides(a))
        if a.local_origin:
            assert list(cfg.flight.local_origin_enu_m) == [float(v) for v in a.local_origin.split(",")]


def test_negative_coordinates_join_their_option() -> None:
    a = cli.parse_args(["run", "--scenario", "scenarios/env1.toml", "--local-origin", "-45,25,0"])
    assert a.local_origin == "-45,25,0"
    assert cli.join_negative_values(["--rate", "-3", "--local-origin", "-1.5,0,0"]) == \
        ["--rate", "-3", "--local-origin=-1.5,0,0"]
