"""Proof that a plain `pip install .` (no extras) gives a working default controller.

Run with the interpreter of a venv that has only `pip install .` in it (`make base-check`
makes one): it copies `tools/` to a temporary folder, so that `smpc_offboard` and
`mock_vehicle` can only come from that venv's site-packages, checks that they do, and flies
the short scenario in-process with the default controller (`tools.sim`). Exit 0 when the
flight reaches the goal, 1 otherwise, with the reason on one line.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="smpc-base-") as tmp:
        shutil.copytree(ROOT / "tools", Path(tmp) / "tools", ignore=shutil.ignore_patterns("__pycache__"))
        where = subprocess.run(
            [sys.executable, "-c", "import smpc_offboard, mock_vehicle, sys; "
             "print(smpc_offboard.__file__); print(mock_vehicle.__file__); print(sys.prefix)"],
            cwd=tmp, capture_output=True, text=True, check=False)
        if where.returncode != 0:
            print(f"base-check: FAILED: the packages do not import: {where.stderr.strip().splitlines()[-1:]}")
            return 1
        pkg, mock, prefix = where.stdout.split()
        checkout = (str(ROOT / "smpc_offboard"), str(ROOT / "mock_vehicle"))
        if pkg.startswith(checkout) or mock.startswith(checkout) or "site-packages" not in pkg \
                or not pkg.startswith(prefix):
            print(f"base-check: FAILED: smpc_offboard came from {pkg}, not from the installed package")
            return 1
        run = subprocess.run([sys.executable, "-m", "tools.sim", str(ROOT / "scenarios/short.toml"), "--json"],
                             cwd=tmp, capture_output=True, text=True, check=False)
        if run.returncode != 0:
            tail = run.stderr.strip().splitlines()[-1:] or run.stdout.strip().splitlines()[-1:]
            print(f"base-check: FAILED: the in-process flight did not run: {tail}")
            return 1
        out = json.loads(run.stdout.strip().splitlines()[-1])
        if not out["goal_reached"]:
            print(f"base-check: FAILED: the short scenario did not reach its goal: {out}")
            return 1
        print(f"base-check: ok: `pip install .` alone ({pkg}) flew the short scenario to its goal in "
              f"{out['goal_time_s']:.1f} s, {out['collisions']} collision steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
