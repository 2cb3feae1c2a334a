"""tools.digests: a flight's digest is its bits (the same flight the same, another not), and
`check` fails on a stored digest that differs."""

import json
import re
from pathlib import Path

import pytest

from smpc_offboard.contracts.scenario import load_scenario
from tools import digests
from tools.procs import REPO_ROOT
from tools.sim import SimOptions, fly

SHORT = load_scenario(REPO_ROOT / "scenarios/short.toml")


def test_a_digest_is_the_flights_bits() -> None:
    a, b = (digests.digest(fly(SHORT, opts=SimOptions(seed=1, seconds=4.0))) for _ in range(2))
    c = digests.digest(fly(SHORT, opts=SimOptions(seed=2, seconds=4.0)))
    assert a == b and re.fullmatch("[0-9a-f]{16}", a)
    assert c != a


def test_the_store_names_every_case_once() -> None:
    data = json.loads(digests.STORE.read_text())
    tags = [(c["experiment"], c["key"], c["seed"]) for c in data["cases"]]
    assert tags == list(digests.CASES) and {"numpy", "blas"} <= set(data["build"])


def test_check_fails_on_a_differing_digest(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    name, key, seed = digests.CASES[2]
    store = tmp_path / "digests.json"
    store.write_text(json.dumps({"build": digests.build(), "cases": [
        {"experiment": name, "key": key, "seed": seed, "digest": "0" * 16}]}))
    code = digests.main(["check", "--only", "2", "--workers", "1", "--store", str(store), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and out["differ"] == 1 and out["cases"][0]["same"] is False
    assert len(out["cases"][0]["digest"]) == 16 and out["cases"][0]["digest"] != "0" * 16
    assert digests.main(["check", "--only", "12"]) == 2  # no such case
