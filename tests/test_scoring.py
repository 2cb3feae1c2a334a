"""The scorer's figures on hand-made tracks with known answers: collision steps by obstacle
and by place on the mission, the path's cusps (cross-track reversals against obstacles
passed), the goal's clearance, and the ledger against the count (tools.stats.ledger)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from tools import scoring as S
from tools.stats import ledger

DT = 0.01
H = 5.55   # the path's height: the take-off's end (z >= H - 1) and the legs' samples fall between the scorer's


def _static(x: float, y: float, r: float) -> tuple[np.ndarray, np.ndarray, float]:
    return np.array([0.0]), np.array([[x, y]]), r


def _corner_track() -> tuple[np.ndarray, np.ndarray]:
    """Up at 1 m/s to H, east 10 m, north 10 m (1 m/s), then a hold at the goal to t = 28 s."""
    t = np.round(np.arange(0.0, 28.0 + DT / 2, DT), 10)
    pos = np.zeros((len(t), 3))
    pos[:, 2] = np.minimum(t, H)
    pos[:, 0] = np.clip(t - H, 0.0, 10.0)
    pos[:, 1] = np.clip(t - H - 10.0, 0.0, 10.0)
    return t, pos


CORNER_PLACES = S.MissionPlaces(np.zeros(3), np.array([[0.0, 0.0, H], [10.0, 0.0, H], [10.0, 10.0, H]]))
CORNER_OBSTACLES = {"s": _static(0.0, 0.0, 0.5), "a": _static(5.0, 0.0, 1.0), "c": _static(10.0, 0.0, 1.0),
                    "g": _static(10.0, 10.0, 1.0)}


def test_collision_steps_by_obstacle_and_place() -> None:
    """10 Hz samples: the start's obstacle during the take-off (z < 4.55: 0.0-4.5 s, 46 steps)
    and after it (4.6-6.0 s, 15, on leg 1); one mid-leg (x 4.05-5.95: 20); one on the corner
    (20, both sides of it); one on the goal (10 arriving, 25 holding)."""
    t, pos = _corner_track()
    armed = np.ones(len(t), dtype=bool)
    score = S.score_tracks(t, pos, armed, CORNER_OBSTACLES, np.array([10.0, 10.0, H]), 1.0)
    assert score.collisions == 46 + 15 + 20 + 20 + 35 and score.goal_reached
    steps = S.sample_steps(t, pos, armed, CORNER_OBSTACLES)
    assert steps is not None
    kinds = {"s": ("static", 0.5), "a": ("gaussian", 1.0), "c": ("random_walk", 1.0), "g": ("static", 1.0)}
    got = {(c.obstacle_id, c.place): (c.steps, round(c.max_depth_m, 6), c.motion)
           for c in S.collision_causes(steps, CORNER_PLACES, kinds)}
    assert got == {("s", "take-off"): (46, 0.5, "static"), ("s", "leg 1"): (15, 0.5, "static"),
                   ("a", "leg 1"): (20, 0.95, "gaussian"), ("c", "corner 1"): (20, 0.95, "random_walk"),
                   ("g", "goal"): (35, 1.0, "static")}


def test_places_along_the_mission() -> None:
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 4.5], [2.0, 0.0, H], [6.0, 0.0, H], [9.0, 0.5, H], [10.0, 4.0, H],
                    [10.0, 8.0, H], [0.0, 0.0, H]])
    assert CORNER_PLACES.places(pts) == ["take-off", "take-off", "leg 1", "leg 1", "corner 1", "leg 2", "goal",
                                         "leg 1"]
    transfer = S.MissionPlaces(np.zeros(3), np.array([[5.0, 0.0, H], [5.0, 20.0, H]]))
    assert transfer.places(np.array([[0.0, 0.0, H], [4.0, 0.0, H], [5.0, 10.0, H]])) == ["transfer", "transfer",
                                                                                           "leg 1"]


def _line_flight(y_of_x: Callable[[np.ndarray], np.ndarray], obstacles: dict[str, tuple[np.ndarray, np.ndarray, float]],
                 length_m: float = 60.0, speed: float = 3.0) -> tuple[S.Steps, S.MissionPlaces]:
    """A take-off to H, then along x at `speed` with the lateral offset y(x), ending at the goal."""
    t_up = H
    t_end = t_up + length_m / speed
    t = np.arange(0.0, t_end + 2.0, DT)
    x = np.clip((t - t_up) * speed, 0.0, length_m)
    y = y_of_x(x)
    pos = np.stack([x, y, np.minimum(t, H)], axis=1)
    vel = np.gradient(pos, t, axis=0)
    steps = S.sample_steps(t, pos, np.ones(len(t), dtype=bool), obstacles, vel_enu_m_s=vel)
    assert steps is not None
    return steps, S.MissionPlaces(np.zeros(3), np.array([[0.0, 0.0, H], [length_m, 0.0, H]]))


def _bump(x: np.ndarray, a: float, b: float, height: float) -> np.ndarray:
    """sin^2 from x = a to x = b, `height` at the middle, 0 outside."""
    inside = (x >= a) & (x <= b)
    return np.where(inside, height * np.sin(math.pi * (x - a) / (b - a)) ** 2, 0.0)


@pytest.mark.parametrize(("name", "y", "obstacles", "reversals", "passed"), [
    # around one obstacle: out, back (one reversal)
    ("detour", lambda x: _bump(x, 12, 28, 3.5), {"o": _static(20.0, 0.0, 2.0)}, 1, 1),
    # a V between two obstacles on the same side: out, back, out again, back (three)
    ("cusp", lambda x: _bump(x, 12, 26, 3.5) + _bump(x, 26, 40, 3.5),
     {"o1": _static(19.0, 0.0, 2.0), "o2": _static(33.0, 0.0, 2.0)}, 3, 2),
    # a slalom: above the first, below the second (two)
    ("slalom", lambda x: _bump(x, 12, 26, 3.0) - _bump(x, 26, 40, 3.0),
     {"o1": _static(19.0, -1.0, 2.0), "o2": _static(33.0, 1.0, 2.0)}, 2, 2),
    # a wobble of 0.47 m/s across the path: inside the 0.5 m/s deadband, not a reversal
    ("wobble", lambda x: 0.1 * np.sin(2 * math.pi * x / 4.0), {}, 0, 0),
])
def test_cusps_on_hand_made_paths(name: str, y: Callable[[np.ndarray], np.ndarray],
                                  obstacles: dict[str, tuple[np.ndarray, np.ndarray, float]], reversals: int,
                                  passed: int) -> None:
    steps, places = _line_flight(y, obstacles)
    got = S.cross_track_cusps(steps, places, goal_tol_m=1.0)
    assert (got.reversals, got.passed) == (reversals, passed), name
    assert got.excess == reversals - passed
    assert got.as_dict() == {"reversals": reversals, "passed": passed, "excess": reversals - passed}


def test_the_deadband_is_what_keeps_a_wobble_out() -> None:
    steps, places = _line_flight(lambda x: 0.1 * np.sin(2 * math.pi * x / 4.0), {})
    wobbly = S.cross_track_cusps(steps, places, goal_tol_m=1.0, deadband_m_s=0.3)
    assert wobbly.reversals >= 25 and wobbly.passed == 0   # 15 periods of 4 m over the 60 m: two a period


def test_an_obstacle_beside_a_detour_is_not_one_passed() -> None:
    """The detour comes within 1.5 m of an obstacle 7.5 m from the path: not passed."""
    beside = {"o": _static(20.0, 0.0, 2.0), "far": _static(20.0, 7.5, 2.5)}
    steps, places = _line_flight(lambda x: _bump(x, 12, 28, 3.5), beside)
    assert float(np.min(steps.clearance_m["far"])) < 1.6
    assert S.cross_track_cusps(steps, places, goal_tol_m=1.0).passed == 1


def test_a_corner_cut_inside_its_zone_is_no_reversal() -> None:
    """Around the corner of an L on a quarter circle of 2 m (inside the 3 m zone): none."""
    t = np.arange(0.0, 40.0, DT)
    s = np.clip((t - H) * 1.0, 0.0, 20.0)               # arc length along the rounded L
    xy = np.zeros((len(t), 2))
    straight1 = s <= 8.0
    arc = (s > 8.0) & (s <= 8.0 + math.pi)
    xy[straight1, 0] = s[straight1]
    phi = (s[arc] - 8.0) / 2.0                            # a 2 m radius quarter circle, centre (8, 2)
    xy[arc] = np.stack([8.0 + 2.0 * np.sin(phi), 2.0 - 2.0 * np.cos(phi)], axis=1)
    rest = s > 8.0 + math.pi
    xy[rest] = np.stack([np.full(rest.sum(), 10.0), 2.0 + (s[rest] - 8.0 - math.pi)], axis=1)
    pos = np.column_stack([xy, np.minimum(t, H)])
    vel = np.gradient(pos, t, axis=0)
    steps = S.sample_steps(t, pos, np.ones(len(t), dtype=bool), {}, vel_enu_m_s=vel)
    assert steps is not None
    places = S.MissionPlaces(np.zeros(3), np.array([[0.0, 0.0, H], [10.0, 0.0, H], [10.0, 20.0 - 8.0 - math.pi + 2.0,
                                                                                     H]]))
    assert S.cross_track_cusps(steps, places, goal_tol_m=1.0).reversals == 0


def test_the_goal_clear_at_the_end() -> None:
    t, pos = _corner_track()
    armed = np.ones(len(t), dtype=bool)
    moving = (np.array([0.0, 20.0]), np.array([[10.0, 10.0], [30.0, 10.0]]), 1.0)  # leaves the goal at 20 s
    steps = S.sample_steps(t, pos, armed, {"m": moving})
    assert steps is not None and S.goal_clear(steps, np.array([10.0, 10.0]))
    steps = S.sample_steps(t, pos, armed, {"m": moving, "g": _static(10.0, 11.2, 1.0)})
    assert steps is not None and not S.goal_clear(steps, np.array([10.0, 10.0]))       # 1.2 < 1.0 + r_safe 0.5


def test_the_ledger_against_the_count() -> None:
    """The exact Poisson interval of 1 collision step in 300 flights is [0.0000844, 0.01857]."""
    inside = ledger([0.01] * 300, [1] + [0] * 299)
    assert inside["verdict"] == "inside" and inside["ratio"] == pytest.approx((1 / 300) / 0.01)
    assert inside["counted_ci95"] == pytest.approx((0.0000844, 0.01857), rel=2e-3)
    under = ledger([0.0001] * 100, [1] * 10 + [0] * 90)        # counted 0.1 per flight [0.048, 0.184]
    assert under["verdict"] == "under" and under["ratio"] == pytest.approx(1000.0)
    over = ledger([5.0] * 300, [0] * 300)
    assert over["verdict"] == "over" and over["ratio"] == 0.0 and over["counted_ci95"][1] < 0.0124
    assert ledger([0.0] * 10, [0] * 10)["ratio"] is None
    with pytest.raises(ValueError):
        ledger([0.1], [0, 0])
