import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mock_vehicle.plant import Airframe
from mock_vehicle.wind import DrydenWind
from smpc_offboard.contracts.scenario import WindSpec, load_scenario

SC = load_scenario(Path(__file__).resolve().parents[1] / "scenarios/short.toml")


def test_dryden_gusts_have_the_given_intensity_and_are_seeded() -> None:
    spec = WindSpec(enabled=True, mean_enu_m_s=(2.0, 0.0, 0.0), sigma_m_s=(1.0, 0.8, 0.4),
                    length_scale_m=(10.0, 10.0, 5.0))  # L/V = 2 s: the 1000 s means are within 4 sigma
    a = DrydenWind(spec, 0.01, seed=4)
    b = DrydenWind(spec, 0.01, seed=4)
    wa = np.array([a.step() for _ in range(100_000)])  # 1000 s
    wb = np.array([b.step() for _ in range(100)])
    np.testing.assert_array_equal(wa[:100], wb)
    np.testing.assert_allclose(wa.mean(axis=0), [2.0, 0.0, 0.0], atol=0.25)
    np.testing.assert_allclose(wa.std(axis=0), [1.0, 0.8, 0.4], rtol=0.2)
    # coloured, not white: strongly correlated over 0.1 s
    assert np.corrcoef(wa[:-10, 0], wa[10:, 0])[0, 1] > 0.9


def test_plus_layout_is_the_papers_allocation() -> None:
    af = Airframe.from_spec(replace(SC.vehicle, rotor_layout="plus"))
    e = af.effectiveness()
    f = np.array([1.0, 2.0, 3.0, 4.0])
    total, mx, my, mz = e @ f
    L, km = SC.vehicle.arm_length_m, SC.vehicle.yaw_moment_coefficient_m
    assert total == 10.0
    assert mx == pytest.approx(L * (f[1] - f[3]))  # u2 = L (F2 - F4)
    assert my == pytest.approx(L * (f[2] - f[0]))  # u3 = L (F3 - F1)
    assert mz == pytest.approx(km * (f[0] - f[1] + f[2] - f[3]))  # u4 = M1 - M2 + M3 - M4
    x = Airframe.from_spec(SC.vehicle)        # PX4 quad X: diagonal rotors spin alike
    ex = x.effectiveness()
    assert np.allclose(ex[3], km * np.array([-1, -1, 1, 1]))
    assert np.allclose(ex[1] @ np.ones(4), 0.0) and np.allclose(ex[2] @ np.ones(4), 0.0)


def test_the_mock_starts_without_scipy_signal() -> None:
    """scipy.signal (about 1.7 s of the mock's start-up here) is imported only by a flight with
    wind: the mock's entry module loads without it, and a DrydenWind brings it in."""
    code = ("import sys, mock_vehicle.__main__; print('scipy.signal' in sys.modules); "
            "from mock_vehicle.wind import DrydenWind; from smpc_offboard.contracts.scenario import WindSpec; "
            "DrydenWind(WindSpec(enabled=True), 0.01, seed=1); print('scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.split() == ["False", "True"], out
