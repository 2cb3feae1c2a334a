from pathlib import Path

import pytest

from smpc_offboard.app.config import help_text, load_config
from smpc_offboard.contracts.tomlconf import ConfigError, parse_override

ROOT = Path(__file__).resolve().parents[1]


def test_example_config_loads_and_overrides_apply() -> None:
    cfg = load_config(ROOT / "config/example.toml", [parse_override("loop.rate_hz=100"),
                                                     parse_override("link.connection=/dev/ttyACM0")])
    assert cfg.loop.rate_hz == 100.0 and cfg.link.connection == "/dev/ttyACM0"
    assert cfg.controller.risk.delta == 0.05 and Path(cfg.scenario).exists()


@pytest.mark.parametrize(("text", "key", "msg"), [
    ("[loop]\nrate_hz = 1000\n", "loop.rate_hz", "<= 200"),
    ("[controller]\nmodel = 'quantum'\n", "controller.model", "one of"),
    ("[flight]\nlocal_origin_enu_m = [1, 2]\n", "flight.local_origin_enu_m", "3 elements"),
    ("[zenoh]\nlisten = 7447\n", "zenoh.listen", "string"),
    ("[linkk]\n", "linkk", "unknown key"),
    ("[controller.weights]\nrho_obstacle = 'lots'\n", "controller.weights.rho_obstacle", "number"),
])
def test_bad_config_names_the_key(tmp_path: Path, text: str, key: str, msg: str) -> None:
    p = tmp_path / "c.toml"
    p.write_text(f'scenario = "{ROOT / "scenarios/short.toml"}"\n' + text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert any(k == key and msg in m for k, m in e.value.problems), e.value.problems


def test_mission_or_scenario_required_and_help_lists_every_section() -> None:
    with pytest.raises(ConfigError, match="scenario"):
        load_config(None)
    text = help_text()
    for section in ("[link]", "[loop]", "[flight]", "[controller]", "[tracker]", "[zenoh]", "[log]"):
        assert section in text
    assert "controller.risk.delta" in text and "flight.local_origin_enu_m" in text
