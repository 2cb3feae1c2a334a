"""Do numba's matrix products give numpy's bits on this machine? (docs/design.md, issue 12)

    python -m tools.blas_bits [--draws 2000] [--json]

A compiled controller step replays the recorded flights only if each of its products rounds as
numpy's did. numba's `a @ b` calls scipy's BLAS, numpy's its own build: this draws seeded
random operands of the step's shapes (matrix by vector and by a 5-column block) and counts the
products whose bits differ. Prints one line per shape; exit code 1 if any differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np
import scipy
from numba import njit

# the condensed QP's products (rows x columns): the turn, the free response, the rows' matrix
SHAPES = ((3, 3), (12, 12), (2, 2), (8, 40), (30, 60), (40, 40), (60, 40), (120, 12), (264, 12))


@njit(cache=False)
def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a @ b


def count_mismatches(draws: int, seed: int = 1) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    out = []
    for rows, cols in SHAPES:
        bad = 0
        for _ in range(draws):
            a = rng.standard_normal((rows, cols))
            x, b = rng.standard_normal(cols), rng.standard_normal((cols, 5))
            bad += int(not np.array_equal(a @ x, _matmul(a, x)))
            bad += int(not np.array_equal(a @ b, _matmul(a, b)))
        out.append({"shape": [rows, cols], "products": 2 * draws, "differ": bad})
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.blas_bits", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=2000, help="operand draws per shape (two products each)")
    ap.add_argument("--json", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rows = count_mismatches(args.draws)
    blas = {"numpy": np.show_config(mode="dicts")["Build Dependencies"]["blas"].get("version"),
            "scipy": scipy.show_config(mode="dicts")["Build Dependencies"]["blas"].get("version")}
    total, differ = sum(r["products"] for r in rows), sum(r["differ"] for r in rows)
    if args.json:
        print(json.dumps({"blas": blas, "shapes": rows, "products": total, "differ": differ}))
    else:
        for r in rows:
            print(f"{r['shape'][0]:4d} x {r['shape'][1]:<3d} {r['products']:6d} products, {r['differ']} differ")
        print(f"numpy's BLAS {blas['numpy']}, scipy's (numba's) {blas['scipy']}: "
              f"{differ} of {total} products differ in their bits")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
