"""tools.tracker_calibration: the NEES with a known answer, and the default tracker's spread on
environment 1's gaussian redraws (honest) and on the same obstacles parked (conservative)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import load_scenario
from tools import tracker_calibration as tc


def test_nees_is_the_error_in_the_spreads_units() -> None:
    assert tc.nees(np.array([1.0, 2.0]), np.diag([1.0, 4.0])) == pytest.approx(2.0)
    assert tc.nees(np.array([3.0, 0.0]), np.array([[9.0, 0.0], [0.0, 1.0]])) == pytest.approx(1.0)


def test_the_tracker_covers_gaussian_redraws_and_parked_obstacles() -> None:
    env1 = load_scenario("scenarios/env1.toml")
    rows = {(r.motion, r.offset_s): r for r in tc.summarize(
        tc.calibrate(env1, "env1", seed=1, seconds=20.0, every_s=0.5, offsets_s=(0.0, 1.0)))}
    for off in (0.0, 1.0):
        r = rows[("gaussian", off)]
        assert r.samples > 150 and r.worlds == 1
        assert 0.9 < r.nees_median < 2.0 and r.beyond_99 < 0.06
    parked = replace(env1, obstacles=tuple(replace(o, motion="static") for o in env1.obstacles))
    parked_rows = {(r.motion, r.offset_s): r for r in tc.summarize(
        tc.calibrate(parked, "parked", seed=1, seconds=20.0, every_s=0.5, offsets_s=(0.0, 1.0)))}
    assert set(parked_rows) == {("static", 0.0), ("static", 1.0)}
    assert all(r.beyond_99 == 0.0 and r.nees_median < 1.39 for r in parked_rows.values())


def test_the_command_line_prints_a_row_per_motion_and_offset(capsys: pytest.CaptureFixture[str]) -> None:
    assert tc.main(["--first-world", "3000", "--worlds", "2", "--seconds", "10", "--offsets", "0,1", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows and {r["offset_s"] for r in rows} == {0.0, 1.0}
    assert all(r["samples"] > 0 and 0.0 <= r["beyond_99"] <= 1.0 for r in rows)
