import copy
import tomllib
from pathlib import Path

import pytest

from smpc_offboard.contracts.scenario import load_scenario, scenario_from_dict
from smpc_offboard.contracts.tomlconf import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def base() -> dict:
    with open(ROOT / "scenarios/short.toml", "rb") as f:
        return tomllib.load(f)


@pytest.mark.parametrize("name", ["env1", "env2", "short"])
def test_shipped_scenarios_load(name: str) -> None:
    s = load_scenario(ROOT / f"scenarios/{name}.toml")
    assert s.name == name
    assert s.vehicle.mass_kg == 1.5


def test_env1_matches_the_paper() -> None:
    s = load_scenario(ROOT / "scenarios/env1.toml")
    centers = {o.center_enu_m for o in s.obstacles}
    assert {(-20.0, 25.0), (5.0, 25.0), (30.0, 25.0)} <= centers
    assert all(o.radius_m == 5.0 for o in s.obstacles)
    assert s.mission.waypoints_enu_m == ((-45.0, 25.0, 10.0), (55.0, 25.0, 10.0))
    s2 = load_scenario(ROOT / "scenarios/env2.toml")
    assert [o.center_enu_m for o in s2.obstacles] == [
        (-25.0, 21.0), (-8.0, 29.0), (9.0, 21.0), (26.0, 29.0), (43.0, 22.0)]


def _set(d: dict, path: str, value: object) -> dict:
    d = copy.deepcopy(d)
    keys = path.split(".")
    cur = d
    for k in keys[:-1]:
        cur = cur[int(k)] if isinstance(cur, list) else cur[k]
    if value is _DEL:
        del cur[keys[-1]]
    else:
        cur[keys[-1]] = value
    return d


_DEL = object()

BAD = [
    ("vehicle.mass_kg", -1.0, "vehicle.mass_kg", "must be >"),
    ("vehicle.mass_kg", "heavy", "vehicle.mass_kg", "must be a number"),
    ("vehicle.wings", 2, "vehicle.wings", "unknown key"),
    ("vehicle.start_enu_m", [1.0, 2.0], "vehicle.start_enu_m", "3 elements"),
    ("vehicle.rotor_layout", "hexa", "vehicle.rotor_layout", "one of"),
    ("vehicle.rotor_max_thrust_n", 3.0, "vehicle.rotor_max_thrust_n", "cannot hover"),
    ("mission.kind", "teleport", "mission.kind", "one of"),
    ("mission.waypoints_enu_m", [[0.0, 0.0, 5.0]], "mission.waypoints_enu_m", "exactly 2"),
    ("mission.speed_m_s", 0.0, "mission.speed_m_s", "must be >"),
    ("mission", _DEL, "mission", "required"),
    ("obstacles.0.radius_m", 0.0, "obstacles[0].radius_m", "must be >"),
    ("obstacles.0.covariance_m2", [[1.0, 2.0], [2.0, 1.0]], "obstacles[0].covariance_m2",
     "positive semi-definite"),
    ("obstacles.0.motion", "teleport", "obstacles[0].motion", "one of"),
    ("obstacles.0.colour", "red", "obstacles[0].colour", "unknown key"),
    ("detector.dropout", 1.5, "detector.dropout", "must be <"),
    ("detector.rate_hz", True, "detector.rate_hz", "must be a number"),
    ("environment.bounds_max_enu_m", [-30.0, 20.0, 20.0], "environment.bounds_max_enu_m",
     "must exceed"),
    ("scenario.name", "", "scenario.name", "must not be empty"),
    ("typo_section", {}, "typo_section", "unknown key"),
]


@pytest.mark.parametrize(("path", "value", "key", "msg"), BAD, ids=[b[0] for b in BAD])
def test_bad_scenarios_name_the_key(path: str, value: object, key: str, msg: str) -> None:
    with pytest.raises(ConfigError) as e:
        scenario_from_dict(_set(base(), path, value))
    keys = [k for k, _ in e.value.problems]
    assert key in keys, e.value.problems
    assert any(msg in m for k, m in e.value.problems if k == key), e.value.problems


def test_all_problems_reported_together() -> None:
    d = _set(_set(base(), "vehicle.mass_kg", -2.0), "detector.noise_m", -1.0)
    with pytest.raises(ConfigError) as e:
        scenario_from_dict(d)
    keys = {k for k, _ in e.value.problems}
    assert {"vehicle.mass_kg", "detector.noise_m"} <= keys


def test_duplicate_obstacle_ids() -> None:
    d = base()
    d["obstacles"] = [d["obstacles"][0], dict(d["obstacles"][0])]
    with pytest.raises(ConfigError, match="duplicate ids: o1"):
        scenario_from_dict(d)


def test_toml_syntax_error_names_file(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[scenario\nname = 1\n")
    with pytest.raises(ConfigError, match="bad.toml.*TOML syntax error"):
        load_scenario(p)
