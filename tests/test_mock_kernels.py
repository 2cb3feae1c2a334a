"""The mock's compiled kernels (mock_vehicle.kernels) against their specification: each
formula written here in plain numpy (rotations through scipy, a library the mock does not
use), matched to a relative 1e-12 over seeded random inputs; then known answers."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from mock_vehicle import kernels
from mock_vehicle.autopilot import Autopilot
from mock_vehicle.plant import Airframe, G, Plant, PlantState
from smpc_offboard.contracts.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SC = load_scenario(ROOT / "scenarios/short.toml")
P_GAINS = np.array([6.5, 6.5, 2.8])
LIMITS = np.radians([220.0, 220.0, 200.0])
PID_GAINS = np.array([[0.15, 0.2, 0.003], [0.15, 0.2, 0.003], [0.2, 0.1, 0.0]])
RTOL = 1e-12


def _close(got: object, want: np.ndarray, rtol: float = RTOL) -> None:
    """Equal to a relative rtol, a component near zero judged against the vector's size."""
    want = np.asarray(want, float)
    np.testing.assert_allclose(np.asarray(got, float), want, rtol=rtol, atol=rtol * max(1.0, float(np.abs(want).max())))


def _unit(rng: np.random.Generator, n: int = 4) -> np.ndarray:
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


# --- the specification, in numpy ---------------------------------------------------------

def spec_quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a * b, as a's left-multiplication matrix times b."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]) @ b


def spec_dcm(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q, scalar_first=True).as_matrix()


def spec_quat_of_dcm(r: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(r).as_quat(scalar_first=True, canonical=True)


T_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def spec_flip(q: np.ndarray) -> np.ndarray:
    """An attitude in the other pair of frames: the quaternion of T R(q) B."""
    return spec_quat_of_dcm(T_ENU_NED @ spec_dcm(q) @ B_FLU_FRD)


def spec_rhs(x: np.ndarray, f_cmd: np.ndarray, af: Airframe, wind: np.ndarray) -> np.ndarray:
    """The rigid body of design.md with lagged rotors: [p, v, q, w, F]' (world ENU, body FLU)."""
    v, q, w, f = x[3:6], x[6:10], x[10:13], x[13:17]
    r = spec_dcm(q / np.linalg.norm(q))
    acc = r[:, 2] * f.sum() / af.mass_kg - np.array([0.0, 0.0, G]) - af.drag_coefficient / af.mass_kg * (v - wind)
    inertia = np.asarray(af.inertia_kg_m2, float)
    dw = (af.effectiveness()[1:] @ f - np.cross(w, inertia * w)) / inertia
    dq = 0.5 * spec_quat_mul(q, np.array([0.0, *w]))
    return np.concatenate([v, acc, dq, dw, (f_cmd - f) / af.motor_time_constant_s])


def spec_rk4(x: np.ndarray, f_cmd: np.ndarray, af: Airframe, wind: np.ndarray, dt: float) -> np.ndarray:
    k1 = spec_rhs(x, f_cmd, af, wind)
    k2 = spec_rhs(x + dt / 2 * k1, f_cmd, af, wind)
    k3 = spec_rhs(x + dt / 2 * k2, f_cmd, af, wind)
    k4 = spec_rhs(x + dt * k3, f_cmd, af, wind)
    out = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    out[6:10] /= np.linalg.norm(out[6:10])
    return out


def spec_thrust(cmd: np.ndarray, k: float, fmax: float) -> np.ndarray:
    c = np.clip(cmd, 0.0, 1.0)
    return fmax * (k * c**2 + (1 - k) * c)


def spec_thrust_inverse(x: float, k: float) -> float:
    """The command in [0, 1] whose thrust is x of the maximum: a root of k c^2 + (1 - k) c - x."""
    if k == 0.0:
        return x
    roots = np.roots([k, 1 - k, -x]).real
    return float(roots[(roots >= -1e-12) & (roots <= 1 + 1e-12)][0])


def spec_attitude_rates(q: np.ndarray, q_sp: np.ndarray, yaw_weight: float, gains: np.ndarray,
                        limits: np.ndarray) -> np.ndarray:
    """PX4's AttitudeControl: the reduced attitude (tilt first), the yaw weighted in, the error
    quaternion's vector part times the P gains, clipped to the rate limits."""
    ez, ezd = spec_dcm(q)[:, 2], spec_dcm(q_sp)[:, 2]
    qred_w = np.sqrt(max((1 + float(np.clip(ez @ ezd, -1, 1))) / 2, 0.0))
    q_red = np.array([qred_w, *(np.cross(ez, ezd) / (2 * qred_w))]) if qred_w > 1e-6 else np.array([0.0, 1, 0, 0])
    qd_red = spec_quat_mul(q_red / np.linalg.norm(q_red), q)
    q_mix = spec_quat_mul(qd_red * [1, -1, -1, -1], q_sp)
    q_mix = -q_mix if q_mix[0] < 0 else q_mix
    q_mix_w = np.array([np.cos(yaw_weight * np.arccos(np.clip(q_mix[0], -1, 1))), 0, 0,
                        np.sin(yaw_weight * np.arcsin(np.clip(q_mix[3], -1, 1)))])
    qe = spec_quat_mul(q * [1, -1, -1, -1], spec_quat_mul(qd_red, q_mix_w))
    qe = -qe if qe[0] < 0 else qe
    return np.clip(2.0 * qe[1:] * gains, -limits, limits)


def spec_rate_pid(rates: np.ndarray, rate_sp: np.ndarray, dt: float, integrate: bool, gains: np.ndarray,
                  rate_int: np.ndarray, prev_rates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(torque, the integrators after the step)."""
    err = rate_sp - rates
    i_new = np.clip(rate_int + gains[:, 1] * err * dt, -0.3, 0.3) if integrate else rate_int
    return gains[:, 0] * err + i_new - gains[:, 2] * (rates - prev_rates) / dt, i_new


def spec_mix(thrust: float, torque: np.ndarray, m_max: np.ndarray, e_inv: np.ndarray, f_min: float, f_max: float,
             k: float) -> np.ndarray:
    """Roll and pitch through the inverse allocation, the collective moved to fit them in
    (not further than the other end's room), then yaw scaled so no rotor saturates more."""
    f_rp = e_inv @ np.array([4 * f_max * thrust, torque[0] * m_max[0], torque[1] * m_max[1], 0.0])
    over, under = f_rp.max() - f_max, f_min - f_rp.min()
    if over > 0 and under <= 0:
        f_rp = f_rp - min(over, -under)
    elif under > 0 and over <= 0:
        f_rp = f_rp + min(under, -over)
    f_yaw = e_inv @ np.array([0.0, 0.0, 0.0, torque[2] * m_max[2]])
    room = np.where(f_yaw > 0, np.maximum(f_max - f_rp, 0.0), np.maximum(f_rp - f_min, 0.0))
    big = np.abs(f_yaw) > 1e-12
    s = min(1.0, *(room[big] / np.abs(f_yaw[big])))
    f = np.clip(f_rp + s * f_yaw, f_min, f_max)
    return np.array([spec_thrust_inverse(v, k) for v in f / f_max])


# --- the kernels match it ---------------------------------------------------------------

def test_quaternion_kernels_match_the_specification() -> None:
    """quat_mul, dcm_rows, dcm_to_quat and flip_frames; every branch of the matrix-to-
    quaternion (random attitudes, and the half turns that make each diagonal term the largest)."""
    rng = np.random.default_rng(20261219)
    qs = [_unit(rng) for _ in range(5000)]
    qs += [np.array(v, float) for v in ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1))]
    qs += [np.array(v, float) / np.sqrt(2) for v in ((0, 1, 1, 0), (1, 0, 0, 1), (0, 0, 1, -1))]
    branches = set()
    for q in qs:
        q = q if q[0] >= 0 else -q
        b = _unit(rng)
        _close(kernels.quat_mul(*q, *b), spec_quat_mul(q, b))
        rows = np.array(kernels.dcm_rows(*q))
        _close(rows, spec_dcm(q))
        back = np.array(kernels.dcm_to_quat(*rows.ravel()))
        assert back[0] >= 0.0
        _close(back * np.sign(back @ q), q)  # w = 0 leaves the sign to the branch
        flipped = np.array(kernels.flip_frames(*q))
        want = spec_flip(q)
        assert flipped[0] >= 0.0
        _close(flipped * np.sign(flipped @ want), want)
        tr = np.trace(rows)
        branches.add(0 if tr > 0 else 1 if rows[0, 0] > rows[1, 1] and rows[0, 0] > rows[2, 2] else
                     2 if rows[1, 1] > rows[2, 2] else 3)
    assert branches == {0, 1, 2, 3}


def test_the_flip_is_its_own_inverse_and_the_documented_cases() -> None:
    level = np.array([1.0, 0.0, 0.0, 0.0])
    # level and facing east in ENU/FLU is yaw +90 deg (facing east) in NED/FRD: (0.707, 0, 0, 0.707)
    _close(kernels.flip_frames(*level), [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
    # facing north in ENU (yaw +90 deg about up) is yaw 0 in NED
    _close(kernels.flip_frames(np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)), level)
    rng = np.random.default_rng(7)
    for _ in range(500):
        q = _unit(rng)
        q = q if q[0] >= 0 else -q
        back = np.array(kernels.flip_frames(*kernels.flip_frames(*q)))
        _close(back * np.sign(back @ q), q)


def test_rigid_body_rhs_and_rk4_match_the_specification() -> None:
    af = Airframe.from_spec(SC.vehicle)
    plant = Plant(af)
    rng = np.random.default_rng(22)
    for _ in range(300):
        x = rng.normal(size=17)
        x[13:] = rng.uniform(0, af.rotor_max_thrust_n, 4)
        f_cmd = rng.uniform(0, af.rotor_max_thrust_n, 4)
        wind = rng.normal(size=3)
        plant.wind_enu_m_s = wind
        _close(plant.derivatives(x, f_cmd), spec_rhs(x, f_cmd, af, wind))
        x[6:10] /= np.linalg.norm(x[6:10])
        _close(kernels.rk4_step(x, f_cmd, plant._body, wind, 0.004), spec_rk4(x, f_cmd, af, wind, 0.004))


@pytest.mark.parametrize("k", [0.0, 0.3, 0.6, 1.0])
def test_thrust_curve_and_its_inverse_match_the_specification(k: float) -> None:
    rng = np.random.default_rng(int(k * 10))
    cmd = np.concatenate([rng.uniform(-0.2, 1.2, 500), [0.0, 1.0]])
    _close(kernels.thrust_curve(cmd, k, 7.0), spec_thrust(cmd, k, 7.0))
    for x in np.concatenate([rng.uniform(0, 1, 200), [0.0, 1.0]]):
        c = kernels.thrust_curve_inverse(float(x), k)
        assert c == pytest.approx(spec_thrust_inverse(float(x), k), rel=RTOL, abs=1e-14)
        assert kernels.thrust_curve(np.array([c]), k, 1.0)[0] == pytest.approx(x, rel=RTOL, abs=1e-15)


def test_attitude_rates_match_the_specification() -> None:
    rng = np.random.default_rng(21)
    for _ in range(2000):
        q, q_sp = _unit(rng), _unit(rng)
        if rng.random() < 0.3:  # small errors, where the rates stay under their limits
            q_sp = spec_quat_mul(q, np.array([1.0, *rng.normal(0.0, 0.05, 3)]))
            q_sp /= np.linalg.norm(q_sp)
        w = float(rng.uniform(0.0, 1.0))
        _close(kernels.attitude_rates(q, q_sp, w, P_GAINS, LIMITS), spec_attitude_rates(q, q_sp, w, P_GAINS, LIMITS))


def test_rate_pid_matches_the_specification() -> None:
    rng = np.random.default_rng(23)
    for _ in range(1000):
        rates, rate_sp, prev = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        ri = rng.uniform(-0.3, 0.3, 3)
        integrate = bool(rng.random() < 0.7)
        want, i_want = spec_rate_pid(rates, rate_sp, 0.004, integrate, PID_GAINS, ri, prev)
        ri_k, prev_k = ri.copy(), prev.copy()
        _close(kernels.rate_pid(rates, rate_sp, 0.004, integrate, PID_GAINS, ri_k, prev_k), want)
        _close(ri_k, i_want)
        assert np.array_equal(prev_k, rates)  # kept for the next D term, as it is


@pytest.mark.parametrize("curve", [0.0, 0.6])
@pytest.mark.parametrize("layout", ["x", "plus"])
def test_the_mixer_matches_the_specification(curve: float, layout: str) -> None:
    sc = replace(SC, vehicle=replace(SC.vehicle, thrust_model_factor=curve, rotor_layout=layout,
                                     rotor_min_thrust_n=0.2))
    ap = Autopilot(sc, seed=0)
    m_max, e_inv, af = ap.control.m_max, ap.control.e_inv, ap.af
    lo, hi = af.rotor_min_thrust_n, af.rotor_max_thrust_n
    rng = np.random.default_rng(24)
    branches = set()
    for _ in range(2000):
        thrust = float(rng.uniform(0.0, 1.0))
        torque = rng.normal(0.0, rng.choice([0.1, 0.3, 1.0]), 3)
        _close(kernels.mix(thrust, torque, m_max, e_inv, lo, hi, curve),
               spec_mix(thrust, torque, m_max, e_inv, lo, hi, curve))
        f_rp = e_inv @ [4 * hi * thrust, torque[0] * m_max[0], torque[1] * m_max[1], 0]
        branches.add((f_rp.max() > hi, f_rp.min() < lo))
    assert branches == {(False, False), (True, False), (False, True), (True, True)}  # every desaturation case


# --- known answers ----------------------------------------------------------------------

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
    ri, prev = np.zeros(3), np.zeros(3)
    w, sp = np.array([0.1, -0.2, 0.0]), np.array([0.5, 0.5, 0.5])
    out = kernels.rate_pid(w, sp, 0.004, True, PID_GAINS, ri, prev)
    err = sp - w
    np.testing.assert_allclose(ri, PID_GAINS[:, 1] * err * 0.004, rtol=RTOL)
    np.testing.assert_allclose(out, PID_GAINS[:, 0] * err + ri - PID_GAINS[:, 2] * w / 0.004, rtol=RTOL)
    for _ in range(20000):  # a held error winds the integrator up to its clip, and no further
        kernels.rate_pid(w, sp, 0.004, True, PID_GAINS, ri, prev)
    assert np.array_equal(ri, np.full(3, 0.3))
    frozen = ri.copy()
    kernels.rate_pid(w, -sp, 0.004, False, PID_GAINS, ri, prev)
    assert np.array_equal(ri, frozen)


@pytest.mark.parametrize("curve", [0.0, 0.6])
def test_mixer_round_trip_and_saturation(curve: float) -> None:
    sc = replace(SC, vehicle=replace(SC.vehicle, thrust_model_factor=curve))
    ap = Autopilot(sc, seed=0)
    af = ap.af

    def thrusts(cmd: np.ndarray) -> np.ndarray:
        return kernels.thrust_curve(cmd, af.thrust_model_factor, af.rotor_max_thrust_n)

    thrust = 0.55
    cmd = ap.control.mix(thrust, np.zeros(3))
    assert np.ptp(cmd) < 1e-12
    assert (cmd[0] == pytest.approx(thrust)) == (curve == 0.0)  # the curve's inverse is used
    np.testing.assert_allclose(thrusts(cmd), thrust * af.rotor_max_thrust_n, rtol=RTOL)
    # a roll torque, unsaturated: the rotors' moments are that torque times the axis' maximum
    wrench = af.effectiveness() @ thrusts(ap.control.mix(thrust, np.array([0.05, 0.0, 0.0])))
    np.testing.assert_allclose(wrench, [4 * af.rotor_max_thrust_n * thrust, 0.05 * ap.control.m_max[0], 0.0, 0.0],
                               atol=1e-9)
    # everything at once: every rotor inside its limits, roll kept ahead of yaw
    cmd = ap.control.mix(0.95, np.array([0.8, 0.0, 1.0]))
    assert np.all((cmd >= 0.0) & (cmd <= 1.0 + 1e-12))  # the curve's inverse at 1 may round to 1 + 1 ulp
    wrench = af.effectiveness() @ thrusts(cmd)
    assert wrench[1] == pytest.approx(0.8 * ap.control.m_max[0], rel=1e-9)
    assert abs(wrench[3]) < 1.0 * ap.control.m_max[2]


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
    fc = kernels.thrust_curve(cmd, af.thrust_model_factor, af.rotor_max_thrust_n)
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
    compiled = [k for k in vars(kernels).values() if hasattr(k, "signatures")]
    assert len(compiled) == 11
    for k in compiled:
        assert len(k.signatures) >= 1, k


def test_a_parameter_write_reaches_the_inner_loops() -> None:
    """The gain vectors are rebuilt after PARAM_SET (ParamTable.version), not kept stale."""
    ap = Autopilot(SC, seed=0)
    ctl, level = ap.control, ap.plant.state.q_enu_flu
    q_sp = _about(0, 0.1)
    before = ctl.attitude_rates(level, q_sp)
    v0 = ap.params.version
    ap.params["MC_ROLL_P"] = 2.0 * float(ap.params["MC_ROLL_P"])
    assert ap.params.version == v0 + 1
    np.testing.assert_allclose(ctl.attitude_rates(level, q_sp), 2.0 * before, rtol=RTOL)
    ap.params.update({"MC_ROLLRATE_MAX": 1.0})  # the rate limit, in deg/s
    np.testing.assert_allclose(ctl.attitude_rates(level, q_sp)[0], math.radians(1.0), rtol=RTOL)
    w, w_sp = np.zeros(3), np.array([0.2, 0.0, 0.0])
    t0 = ctl.rate_torques(w, w_sp, 0.004, True)[0]
    ap.params["MC_ROLLRATE_P"] = 0.0
    ap.params["MC_ROLLRATE_D"] = 0.0
    t1 = ctl.rate_torques(w, w_sp, 0.004, True)[0]
    i_gain = float(ap.params["MC_ROLLRATE_I"])
    assert t0 > 0.0 and t1 == ctl.rate_int[0] == pytest.approx(2 * i_gain * 0.2 * 0.004, rel=RTOL)  # I alone
