"""tools.scoring's vehicle-pair counts against known answers: on one clock (score_pairs) and
from logs recorded apart (score_truth_pairs), where a vehicle counts only within its own log."""

from __future__ import annotations

import numpy as np

from tools.scoring import score_pairs, score_truth_pairs


def _log(t: np.ndarray, x: np.ndarray, armed: bool = True) -> dict[str, np.ndarray]:
    return {"t_unix_s": t, "x_enu_m": x, "y_enu_m": np.zeros_like(t), "z_enu_m": np.full_like(t, 10.0),
            "armed": np.full_like(t, 1.0 if armed else 0.0)}


def test_two_vehicles_head_on_on_one_clock() -> None:
    t = np.arange(0.0, 10.0 + 1e-9, 0.1)                 # 101 samples at 10 Hz
    pos = np.zeros((2, len(t), 3))
    pos[0, :, 0], pos[1, :, 0] = t - 5.0, 5.0 - t        # they meet at t = 5, 2 m/s apart
    s = score_pairs(t, pos, np.ones((2, len(t)), bool), np.array([0.5, 0.5]))
    # inside 1 m for |2 t - 10| < 1: t in (4.5, 5.5): the samples 4.6 ... 5.4
    assert (s.steps, s.events, s.pairs, s.samples) == (9, 1, {"0-1": 9}, 101)
    assert s.min_distance_m < 1e-9 and abs(s.min_clearance_m + 1.0) < 1e-9


def test_logs_recorded_apart_count_each_vehicle_only_within_its_own_log() -> None:
    t_a = np.arange(100.0, 110.0 + 1e-9, 0.02)           # 50 Hz, the whole time
    t_b = np.arange(100.0, 103.05, 0.02)                 # ends at 103.04 s: gone after
    t_c = np.arange(103.95, 110.0 + 1e-9, 0.02)          # starts at 103.95 s (off the 10 Hz grid: no ties)
    a = _log(t_a, np.zeros_like(t_a))                     # parked at x = 0
    b = _log(t_b, np.full_like(t_b, 0.2))                 # beside a until its log ends: 3 s of contact
    c = _log(t_c, 0.2 * (t_c - 103.95))                   # leaves a at 0.2 m/s: within 1 m for 5 s
    s = score_truth_pairs([a, b, c], np.full(3, 0.5))
    assert s.pairs["0-1"] == 31                           # 100.0 ... 103.0 at 10 Hz
    assert s.pairs["0-2"] == 50                           # 104.0 ... 108.9: x < 1
    assert "1-2" not in s.pairs                           # never recorded at the same time
    # a window all logs share (103.95-103.04: none) would have seen no pair at all
    assert s.samples == 101 and s.events == 2
    idle = score_truth_pairs([a, _log(t_b, np.zeros_like(t_b), armed=False)], np.full(2, 0.5))
    assert idle.steps == 0                               # disarmed on the ground beside it: no collision
