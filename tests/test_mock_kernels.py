"""Known answers for the mock's compiled kernels (mock_vehicle.kernels)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from mock_vehicle import kernels
from mock_vehicle.autopilot import Autopilot
from mock_vehicle.plant import Airframe, Plant, PlantState
from smpc_offboard.contracts.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SC = load_scenario(ROOT / "scenarios/short.toml")
P_GAINS = np.array([6.5, 6.5, 2.8])
LIMITS = np.radians([220.0, 220.0, 200.0])


def _about(axis: int, angle: float) -> np.ndarray:
    q = np.zeros(4)
    q[0], q[1 + axis] = math.cos(angle / 2), math.sin(angle / 2)
    return q


def test_attitude_rates_known_answers() -> None:
    level = np.array([1.0, 0.0, 0.0, 0.0])
    assert np.array_equal(kernels.attitude_rates(level, level, 0.4, P_GAINS, LIMITS), np.zeros(3))
    # a roll error: the tilt is corrected in full, 2 sin(theta / 2) P
    r = kernels.attitude_rates(level, _about(0, 0.1), 0.4, P_GAINS, LIMITS)
    np.testing.assert_allclose(r, [2 * math.sin(0.05) * 6.5, 0.0, 0.0], atol=1e-12)
    # a yaw error: weighted by MC_YAW_WEIGHT, 2 sin(w psi / 2) P_yaw
    r = kernels.attitude_rates(level, _about(2, 0.5), 0.4, P_GAINS, LIMITS)
    np.testing.assert_allclose(r, [0.0, 0.0, 2 * math.sin(0.4 * 0.25) * 2.8], atol=1e-12)
    # a large pitch error: clipped to the rate limit
    r = kernels.attitude_rates(level, _about(1, -2.5), 0.4, P_GAINS, LIMITS)
    np.testing.assert_allclose(r, [0.0, -LIMITS[1], 0.0], atol=1e-12)


def test_rate_pid_terms_and_integrator_clip() -> None:
    gains = np.array([[0.15, 0.2, 0.003], [0.15, 0.2, 0.003], [0.2, 0.1, 0.0]])
    ri, prev = np.zeros(3), np.zeros(3)
    w, sp = np.array([0.1, -0.2, 0.0]), np.array([0.5, 0.5, 0.5])
    out = kernels.rate_pid(w, sp, 0.004, True, gains, ri, prev)
    err = sp - w
    np.testing.assert_allclose(ri, gains[:, 1] * err * 0.004, rtol=1e-15)
    np.testing.assert_allclose(out, gains[:, 0] * err + ri - gains[:, 2] * w / 0.004, rtol=1e-14)
    assert np.array_equal(prev, w)
    for _ in range(20000):  # a held error winds the integrator up to its clip, and no further
        kernels.rate_pid(w, sp, 0.004, True, gains, ri, prev)
    assert np.array_equal(ri, np.full(3, 0.3))
    frozen = ri.copy()
    kernels.rate_pid(w, -sp, 0.004, False, gains, ri, prev)
    assert np.array_equal(ri, frozen)


@pytest.mark.parametrize("curve", [0.0, 0.6])
def test_mixer_round_trip_and_saturation(curve: float) -> None:
    sc = replace(SC, vehicle=replace(SC.vehicle, thrust_model_factor=curve))
    ap = Autopilot(sc, seed=0)
    af = ap.af
    thrust = 0.55
    cmd = ap._mix(thrust, np.zeros(3))
    assert np.ptp(cmd) < 1e-12
    assert (cmd[0] == pytest.approx(thrust)) == (curve == 0.0)  # the curve's inverse is used
    f = kernels.thrust_curve(cmd, af.thrust_model_factor, 1.0 - af.thrust_model_factor, af.rotor_max_thrust_n)
    np.testing.assert_allclose(f, thrust * af.rotor_max_thrust_n, rtol=1e-12)
    # a roll torque, unsaturated: the rotors' moments are that torque times the axis' maximum
    cmd = ap._mix(thrust, np.array([0.05, 0.0, 0.0]))
    f = kernels.thrust_curve(cmd, af.thrust_model_factor, 1.0 - af.thrust_model_factor, af.rotor_max_thrust_n)
    wrench = af.effectiveness() @ f
    np.testing.assert_allclose(wrench, [4 * af.rotor_max_thrust_n * thrust, 0.05 * ap._m_max[0], 0.0, 0.0],
                               atol=1e-9)
    # everything at once: every rotor inside its limits, roll kept ahead of yaw
    cmd = ap._mix(0.95, np.array([0.8, 0.0, 1.0]))
    assert np.all((cmd >= 0.0) & (cmd <= 1.0 + 1e-12))  # the curve's inverse at 1 rounds to 1 + 1 ulp
    f = kernels.thrust_curve(cmd, af.thrust_model_factor, 1.0 - af.thrust_model_factor, af.rotor_max_thrust_n)
    wrench = af.effectiveness() @ f
    assert wrench[1] == pytest.approx(0.8 * ap._m_max[0], rel=1e-9)
    assert abs(wrench[3]) < 1.0 * ap._m_max[2]


def test_rk4_step_against_an_adaptive_integrator() -> None:
    af = Airframe.from_spec(SC.vehicle)
    st = PlantState()
    st.pos_enu_m = np.array([0.0, 0.0, 100.0])
    st.q_enu_flu = _about(0, 0.2)
    st.rates_flu_rad_s = np.array([0.5, -1.0, 2.0])
    st.rotor_thrust_n = np.array([2.0, 3.0, 2.5, 2.2])
    p = Plant(af, st)
    p.wind_enu_m_s = np.array([1.0, -2.0, 0.0])
    cmd = np.array([0.7, 0.4, 0.6, 0.5])
    fc = kernels.thrust_curve(cmd, af.thrust_model_factor, 1.0 - af.thrust_model_factor, af.rotor_max_thrust_n)
    x0 = st.vector()
    ref = solve_ivp(lambda _t, x: p.derivatives(x, fc), (0.0, 1.0), x0, rtol=1e-11, atol=1e-12).y[:, -1]
    for _ in range(250):
        p.step(0.004, cmd)
    x1 = p.state.vector()
    np.testing.assert_allclose(x1[:6], ref[:6], atol=1e-7)
    q_ref = ref[6:10] / np.linalg.norm(ref[6:10])
    np.testing.assert_allclose(x1[6:10] * np.sign(x1[6] * q_ref[0]), q_ref, atol=1e-7)
    np.testing.assert_allclose(x1[10:], ref[10:], atol=1e-7)
    assert np.linalg.norm(x1[6:10]) == pytest.approx(1.0, abs=1e-15)


def test_warm_up_compiles_every_kernel() -> None:
    kernels.warm_up()
    for k in (kernels.rigid_body_rhs, kernels.rk4_step, kernels.thrust_curve, kernels.quat_mul,
              kernels.attitude_rates, kernels.rate_pid, kernels.mix):
        assert len(k.signatures) >= 1, k


def test_a_parameter_write_reaches_the_inner_loops() -> None:
    """The gain vectors are rebuilt after PARAM_SET (ParamTable.version), not kept stale."""
    ap = Autopilot(SC, seed=0)
    q_sp = _about(0, 0.1)
    before = ap.attitude_control(q_sp)
    v0 = ap.params.version
    ap.params["MC_ROLL_P"] = 2.0 * float(ap.params["MC_ROLL_P"])
    assert ap.params.version == v0 + 1
    np.testing.assert_allclose(ap.attitude_control(q_sp), 2.0 * before, rtol=1e-15)
    ap.params.update({"MC_ROLLRATE_MAX": 1.0})  # the rate limit, in deg/s
    np.testing.assert_allclose(ap.attitude_control(q_sp)[0], math.radians(1.0), rtol=1e-15)
    w_sp = np.array([0.2, 0.0, 0.0])
    ap.landed = False  # in the air: the integrator runs
    t0 = ap._rate_control(w_sp, 0.004, 0.5)[0]
    ap.params["MC_ROLLRATE_P"] = 0.0
    ap.params["MC_ROLLRATE_D"] = 0.0
    ap._prev_rates[:] = 0.0
    t1 = ap._rate_control(w_sp, 0.004, 0.5)[0]
    i_gain = float(ap.params["MC_ROLLRATE_I"])
    assert t0 > 0.0 and t1 == ap._rate_int[0] == pytest.approx(2 * i_gain * 0.2 * 0.004, rel=1e-12)  # I alone


def _rows_py(w: float, x: float, y: float, z: float) -> tuple[tuple[float, ...], ...]:
    """mock_vehicle.frames' quaternion -> matrix before the kernels, in Python floats."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _quat_py(r: tuple[tuple[float, ...], ...]) -> tuple[float, ...]:
    """mock_vehicle.frames.dcm_to_quat before the kernels, in Python floats."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = r
    tr = a00 + a11 + a22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s)
    elif a00 > a11 and a00 > a22:
        s = 2.0 * math.sqrt(1.0 + a00 - a11 - a22)
        q = ((a21 - a12) / s, 0.25 * s, (a01 + a10) / s, (a02 + a20) / s)
    elif a11 > a22:
        s = 2.0 * math.sqrt(1.0 + a11 - a00 - a22)
        q = ((a02 - a20) / s, (a01 + a10) / s, 0.25 * s, (a12 + a21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + a22 - a00 - a11)
        q = ((a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


def test_frame_flips_are_the_python_ones_bit_for_bit() -> None:
    """kernels.dcm_rows, dcm_to_quat and flip_frames against the scalar Python they replaced,
    over every branch of the matrix-to-quaternion (random attitudes, and the half turns that
    make each diagonal term the largest)."""
    rng = np.random.default_rng(20261219)
    qs = [q / np.linalg.norm(q) for q in rng.normal(size=(20000, 4))]
    qs += [np.array(v, float) for v in ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (0, 1, 1, 0))]
    branches = set()
    for q in qs:
        w, x, y, z = (float(v) for v in q)
        r = _rows_py(w, x, y, z)
        assert kernels.dcm_rows(w, x, y, z) == r
        assert kernels.dcm_to_quat(*(v for row in r for v in row)) == _quat_py(r)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
        flipped = ((r10, -r11, -r12), (r00, -r01, -r02), (-r20, r21, r22))
        assert kernels.flip_frames(w, x, y, z) == _quat_py(flipped)
        tr = r00 + r11 + r22
        branches.add(0 if tr > 0 else 1 if r00 > r11 and r00 > r22 else 2 if r11 > r22 else 3)
    assert branches == {0, 1, 2, 3}
