"""tools.tracker_calibration: the NEES with a known answer, the pooling and the time matching,
and the default tracker's spread on environment 1's gaussian redraws (about honest: 2-3.5 %
beyond the 99 % ellipse) and on the same obstacles parked (conservative)."""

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
        assert 1.0 < r.nees_median < 1.9 and r.beyond_99 < 0.045   # 1.47-1.65 and 2.2-3.5 % measured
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


def test_summarize_pools_and_resamples_worlds() -> None:
    """World a: 10 samples, one beyond the ellipse; world b: 30, none: 1/40 pooled (not the mean
    of 10 % and 0 %), the median of the 40, an interval that holds it; one world: no interval."""
    a = [tc.Sample("a", "static", 1.0, 10.0)] + [tc.Sample("a", "static", 1.0, 1.0)] * 9
    b = [tc.Sample("b", "static", 1.0, 0.5)] * 30
    (row,) = tc.summarize(a + b)
    assert (row.samples, row.worlds, row.beyond_99, row.nees_median) == (40, 2, 0.025, 0.5)
    assert row.beyond_99_ci95 is not None and row.beyond_99_ci95[0] <= 0.025 <= row.beyond_99_ci95[1]
    (alone,) = tc.summarize(a)
    assert alone.beyond_99 == 0.1 and alone.beyond_99_ci95 is None


def test_each_ask_meets_the_truth_at_each_offset_it_reaches() -> None:
    """Asks every 0.5 s from 1 s to 5 s (9); an offset of 0 is met at the ask itself (9 each),
    one of 1 s only by the asks up to 4 s (7 each)."""
    env1 = load_scenario("scenarios/env1.toml")
    parked = replace(env1, obstacles=tuple(replace(o, motion="static") for o in env1.obstacles))
    rows = {r.offset_s: r for r in tc.summarize(tc.calibrate(parked, "p", 1, 5.0, 0.5, (0.0, 1.0)))}
    n = len(env1.obstacles)
    assert (rows[0.0].samples, rows[1.0].samples) == (9 * n, 7 * n)

