"""tools.blas_bits: its count of numba's matrix products against numpy's, and its exit code."""

import json

import pytest

from tools import blas_bits


def test_counts_every_product_and_exits_by_the_count(capsys: pytest.CaptureFixture[str]) -> None:
    code = blas_bits.main(["--draws", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert out["products"] == 2 * 3 * len(blas_bits.SHAPES) == sum(r["products"] for r in out["shapes"])
    assert 0 <= out["differ"] <= out["products"]
    assert code == (1 if out["differ"] else 0)
    assert [tuple(r["shape"]) for r in out["shapes"]] == list(blas_bits.SHAPES)
