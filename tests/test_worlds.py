"""tools.worlds: a seed is a world, bit for bit; over 500 worlds the missions, obstacles and
motions stay in their ranges, the start and the goal clear of every obstacle's reach, each
obstacle is what the description says; the TOML files load back as the same scenario."""

from __future__ import annotations

import math
import tomllib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import load_scenario, scenario_from_dict
from smpc_offboard.contracts.tomlconf import ConfigError
from tools import worlds as W

N = 500
WORLDS = [W.generate_world(seed) for seed in range(1, N + 1)]
K = W.Knobs()


def test_a_seed_is_a_world() -> None:
    for seed in (1, 2, 77):
        a, b = W.generate_world(seed), W.generate_world(seed)
        assert a == b and W.to_toml(a) == W.to_toml(b)
    assert W.generate(3) == WORLDS[2].scenario
    assert len({W.to_toml(w) for w in WORLDS[:50]}) == 50
    assert W.generate(7, legs=(2, 2)) != W.generate(7)          # the knobs are part of the world


def test_missions_in_their_ranges() -> None:
    legs = Counter()
    for w in WORLDS:
        m = w.scenario.mission
        pts = np.asarray(m.waypoints_enu_m)
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        legs[len(lengths)] += 1
        assert m.kind == "waypoints" and 1 <= len(lengths) <= 3
        assert np.all((lengths >= 6.0 - 1e-9) & (lengths <= 14.0 + 1e-9))
        assert 2.0 <= m.speed_m_s <= 4.0 and np.all(pts[:, 2] == pts[0, 2]) and 5.0 <= pts[0, 2] <= 8.0
        assert np.allclose(pts[0, :2], w.scenario.vehicle.start_enu_m[:2])   # the take-off is straight up
    assert min(legs.values()) > N / 5, legs


def test_obstacles_and_motions_in_their_ranges() -> None:
    motions: Counter[str] = Counter()
    for w in WORLDS:
        obs = w.scenario.obstacles
        assert 4 <= len(obs) <= 10 and [o.id for o in obs] == [f"o{i + 1}" for i in range(len(obs))]
        for o in obs:
            motions[o.motion] += 1
            assert 2.0 <= o.radius_m <= 6.0
            if o.motion == "gaussian":
                lam = np.linalg.eigvalsh(np.asarray(o.covariance_m2))
                assert 0.25 - 1e-9 <= lam[0] and lam[1] <= 2.0 + 1e-9
            if o.motion == "constant_velocity":
                assert 0.2 - 1e-9 <= math.hypot(*o.velocity_enu_m_s) <= 1.0 + 1e-9
            if o.motion == "random_walk":
                assert 0.5 <= o.max_offset_m <= 2.5
    total = sum(motions.values())
    assert set(motions) == set(W.MOTIONS) and all(n > 0.1 * total for n in motions.values()), motions


def test_start_and_goal_clear_of_every_reach() -> None:
    for w in WORLDS:
        sc = w.scenario
        horizon = W.time_limit_s(sc)
        start, goal = np.asarray(sc.vehicle.start_enu_m[:2]), np.asarray(sc.mission.waypoints_enu_m[-1][:2])
        assert w.goal_clear and "goal clear" in sc.scenario.description
        for o in sc.obstacles:
            assert W.clear_of(start, o, horizon, K.clear_margin_m), (w.seed, o.id)
            assert W.clear_of(goal, o, horizon, K.clear_margin_m), (w.seed, o.id)


def test_each_obstacle_is_what_its_role_says() -> None:
    kinds: Counter[str] = Counter()
    for w in WORLDS:
        sc = w.scenario
        wps = np.asarray(sc.mission.waypoints_enu_m)[:, :2]
        by_id = {o.id: o for o in sc.obstacles}
        assert [r.obstacle_id for r in w.roles] == list(by_id)
        for r in w.roles:
            o, c = by_id[r.obstacle_id], np.asarray(by_id[r.obstacle_id].center_enu_m)
            kinds[r.kind] += 1
            assert r.text(o) in sc.scenario.description
            v = np.asarray(o.velocity_enu_m_s)
            if r.kind == "corner":
                assert 1 <= r.leg <= len(wps) - 2          # an interior waypoint
                at = c + v * r.time_s if o.motion == "constant_velocity" else c
                assert np.linalg.norm(at - wps[r.leg]) < (1e-6 if o.motion == "constant_velocity" else o.radius_m)
            elif r.kind == "crossing":
                a, b = wps[r.leg - 1], wps[r.leg]
                assert o.motion == "constant_velocity" and W.segment_distance(c + v * r.time_s, a, b) < 1e-6
            elif r.kind == "pair":
                p = by_id[r.partner]
                gap = np.linalg.norm(c - np.asarray(p.center_enu_m)) - o.radius_m - p.radius_m
                assert gap == pytest.approx(r.gap_m, abs=2e-3) and 1.5 - 2e-3 <= gap <= 4.0 + 2e-3
                assert "constant_velocity" not in (o.motion, p.motion)
    assert min(kinds[k] for k in ("corner", "crossing", "pair", "near")) > 50, kinds


def test_a_waypoint_inside_an_obstacle_with_its_probability() -> None:
    """waypoint_inside_probability 1: every interior waypoint covered (where a placement keeps start and goal clear)."""
    ws = [W.generate_world(s, W.make_knobs({"legs": (3, 3), "waypoint_inside_probability": 1.0})) for s in range(40)]
    covered = sum(r.kind == "corner" for w in ws for r in w.roles)
    assert covered >= 0.9 * 2 * len(ws)
    none = [W.generate_world(s, W.make_knobs({"waypoint_inside_probability": 0.0})) for s in range(40)]
    assert not any(r.kind == "corner" for w in none for r in w.roles)


def test_a_goal_crossing_obstacle_when_asked() -> None:
    """goal_crossing_probability 1: an obstacle over the goal when the drone gets there, in
    every world where one can keep the start clear."""
    crossed = 0
    for seed in range(20):
        w = W.generate_world(seed, W.make_knobs({"goal_crossing_probability": 1.0}))
        role = next((r for r in w.roles if r.kind == "goal-crossing"), None)
        assert (role is None) == w.goal_clear and ("goal crossed" in w.scenario.scenario.description) != w.goal_clear
        if role is None:
            continue
        crossed += 1
        o = next(o for o in w.scenario.obstacles if o.id == role.obstacle_id)
        at = np.asarray(o.center_enu_m) + np.asarray(o.velocity_enu_m_s) * role.time_s
        assert np.linalg.norm(at - np.asarray(w.scenario.mission.waypoints_enu_m[-1][:2])) < 1e-6
        assert W.clear_of(np.zeros(2), o, W.time_limit_s(w.scenario), K.clear_margin_m)   # the start still clear
    assert crossed >= 16


def test_knobs_are_checked_by_name() -> None:
    sc = W.generate(11, legs=(2, 2), obstacles=(6, 6), speed_m_s=[3.0, 3.0])
    assert len(sc.mission.waypoints_enu_m) == 3 and len(sc.obstacles) == 6 and sc.mission.speed_m_s == 3.0
    with pytest.raises(ConfigError, match="legz"):
        W.generate(1, legz=(1, 2))
    with pytest.raises(ConfigError, match="radius_m"):
        W.make_knobs({"radius_m": (6.0, 2.0)})


def test_scenarios_round_trip_through_toml(tmp_path: Path) -> None:
    for w in WORLDS[:100]:
        assert scenario_from_dict(tomllib.loads(W.to_toml(w))) == w.scenario
    lines: list[str] = []
    assert W.main(["--seed", "5", "--count", "3", "--out", str(tmp_path), "--set", "legs=[2, 2]"], lines.append) == 0
    assert [Path(p).name for p in lines] == ["world-5.toml", "world-6.toml", "world-7.toml"]
    assert load_scenario(tmp_path / "world-6.toml") == W.generate(6, legs=(2, 2))
    assert W.main(["--seed", "1", "--out", str(tmp_path), "--set", "nope=1"]) == 2
