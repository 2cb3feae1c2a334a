"""Known answers for the mock's plant and autopilot (classes stepped with explicit dt)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mock_vehicle import frames as fr
from mock_vehicle.autopilot import Autopilot, Mode
from mock_vehicle.plant import Airframe, G, Plant, PlantState, eq3_euler_rhs
from smpc_offboard.contracts.scenario import load_scenario
from tests.test_mock_kernels import B_FLU_FRD, T_ENU_NED, spec_attitude_rates, spec_dcm, spec_flip

ROOT = Path(__file__).resolve().parents[1]
SC = load_scenario(ROOT / "scenarios/short.toml")


def test_free_fall_with_linear_drag() -> None:
    af = Airframe.from_spec(SC.vehicle)
    st = PlantState()
    st.pos_enu_m = np.array([0.0, 0.0, 500.0])
    p = Plant(af, st)
    dt, T = 0.004, 4.0
    for _ in range(int(T / dt)):
        p.step(dt, np.zeros(4))
    m, c = af.mass_kg, af.drag_coefficient
    vz = -(m * G / c) * (1 - np.exp(-c * T / m))
    z = 500.0 - (m * G / c) * (T - (m / c) * (1 - np.exp(-c * T / m)))
    assert p.state.vel_enu_m_s[2] == pytest.approx(vz, rel=1e-6)
    assert p.state.pos_enu_m[2] == pytest.approx(z, rel=1e-6)


def test_torque_free_spin_conserves_momentum_and_energy() -> None:
    af = replace(Airframe.from_spec(SC.vehicle), inertia_kg_m2=np.array([0.02, 0.03, 0.05]))
    st = PlantState()
    st.pos_enu_m = np.array([0.0, 0.0, 1e4])
    st.rates_flu_rad_s = np.array([0.3, 4.0, 0.5])  # near the unstable intermediate axis
    p = Plant(af, st)

    def momentum_energy() -> tuple[np.ndarray, float]:
        w = p.state.rates_flu_rad_s
        r = fr.quat_to_dcm(p.state.q_enu_flu)
        return r @ (af.inertia_kg_m2 * w), 0.5 * float(w @ (af.inertia_kg_m2 * w))

    l0, e0 = momentum_energy()
    for _ in range(4000):
        p.step(0.001, np.zeros(4))
    l1, e1 = momentum_energy()
    assert np.linalg.norm(l1 - l0) / np.linalg.norm(l0) < 1e-6
    assert abs(e1 - e0) / e0 < 1e-6
    assert abs(p.state.rates_flu_rad_s[1] - 4.0) > 0.1  # it did tumble: a real test


def test_euler_and_quaternion_forms_agree_for_small_motions() -> None:
    af = Airframe.from_spec(SC.vehicle)  # rotors start at their command: the lag plays no part
    e = af.effectiveness()
    st = PlantState()
    st.pos_enu_m = np.array([0.0, 0.0, 50.0])
    u = np.array([af.mass_kg * G * 1.02, 0.004, -0.003, 0.001])
    f = np.linalg.solve(e, u)
    st.rotor_thrust_n = f.copy()
    p = Plant(af, st)
    x = np.zeros(12)
    x[2] = 50.0
    dt = 0.002
    for _ in range(1000):
        p.step(dt, f / af.rotor_max_thrust_n)

        def rhs(y: np.ndarray) -> np.ndarray:
            return eq3_euler_rhs(y, u, af.mass_kg, af.inertia_kg_m2, af.drag_coefficient)

        k1 = rhs(x)
        k2 = rhs(x + dt / 2 * k1)
        k3 = rhs(x + dt / 2 * k2)
        k4 = rhs(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.linalg.norm(p.state.pos_enu_m - x[0:3]) < 2e-3
    assert abs(x[6]) > 0.05  # it rolled enough to matter


def _airborne(alt: float = 20.0, **kw: object) -> Autopilot:
    sc = replace(SC, vehicle=replace(SC.vehicle, start_enu_m=(0.0, 0.0, alt)))
    ap = Autopilot(sc, **kw)  # type: ignore[arg-type]
    ap.plant.state.rotor_thrust_n[:] = ap.af.mass_kg * G / 4
    ap.plant.on_ground = False
    ap.land.landed = False
    ap.armed = True
    q = fr.q_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    for _ in range(300):
        ap.on_attitude_target(q, ap.hover_thrust_normalized, 7)
        ap.step()
    assert ap.command(176, (1, 6, 0)) == 0 and ap.mode is Mode.OFFBOARD
    return ap


def test_hover_holds_altitude_at_mpc_thr_hover() -> None:
    ap = _airborne()
    z0 = ap.true_state.pos_enu_m[2]
    q = fr.q_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    for i in range(250 * 5):
        if i % 5 == 0:
            ap.on_attitude_target(q, ap.params["MPC_THR_HOVER"], 7)
        ap.step()
    assert abs(ap.true_state.pos_enu_m[2] - z0) < 0.05
    assert np.linalg.norm(ap.true_state.vel_enu_m_s) < 0.02


def test_roll_step_response(capsys: pytest.CaptureFixture[str]) -> None:
    """The attitude loop's roll step: its 63 % rise time sets the SMPC's lag model."""
    ap = _airborne()
    r = np.deg2rad(10.0)
    q = fr.q_enu_flu_to_ned_frd(np.array([np.cos(r / 2), np.sin(r / 2), 0, 0]))
    rolls = []
    for i in range(500):
        if i % 5 == 0:
            ap.on_attitude_target(q, ap.hover_thrust_normalized / np.cos(r), 7)
        ap.step()
        rolls.append(np.arcsin(fr.quat_to_dcm(ap.true_state.q_enu_flu)[2, 1]))
    rolls_a = np.asarray(rolls)
    rise = (int(np.argmax(rolls_a >= 0.63 * r)) + 1) * ap.dt
    with capsys.disabled():
        print(f"\nmock roll step 10 deg: 63% rise time {rise:.3f} s, peak {np.degrees(rolls_a.max()):.2f} deg")
    assert 0.1 <= rise <= 0.35
    assert abs(rolls_a[-1] - r) < np.deg2rad(0.5)


def test_px4_checked_attitude_cases_move_the_right_way() -> None:
    for q_ned, expect in (([0.996, 0.0, -0.087, 0.0], "north"), (None, "east")):
        ap = _airborne(40.0)
        if q_ned is None:  # roll +10 deg at PX4 yaw 0
            a = np.deg2rad(10) / 2
            q_ned = [np.cos(a), np.sin(a), 0.0, 0.0]
        for i in range(250 * 2):
            if i % 5 == 0:
                ap.on_attitude_target(np.array(q_ned), ap.hover_thrust_normalized / 0.985, 7)
            ap.step()
        v = ap.true_state.vel_enu_m_s
        if expect == "north":
            assert v[1] > 1.0 and abs(v[0]) < 0.3
        else:
            assert v[0] > 1.0 and abs(v[1]) < 0.3


def test_offboard_loss_failsafe_within_one_period() -> None:
    ap = _airborne(20.0)
    last = ap.t
    while ap.mode is Mode.OFFBOARD and ap.t < last + 3.0:
        ap.step()
    assert ap.mode is Mode.POSCTL
    assert 1.0 <= ap.t - last <= 1.0 + 2 * ap.dt
    fs = [e for e in ap.counters.events if e.kind == "mock.failsafe"]
    assert len(fs) == 1 and fs[0]["what"] == "offboard lost" and fs[0].severity == "critical"


def test_thrust_ignored_is_not_proof_of_life() -> None:
    ap = Autopilot(SC)
    q = fr.q_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    for _ in range(500):
        ap.on_attitude_target(q, 0.0, 7 | 64)
        ap.step()
    assert not ap.offboard_stream_live()
    assert ap.command(176, (1, 6, 0)) == 0 and ap.mode is Mode.OFFBOARD  # PX4 main: entered without a stream
    assert ap.command(400, (1,)) == 1 and not ap.armed                     # ... but arming is refused
    legacy = Autopilot(SC, legacy_offboard_reject=True)
    assert legacy.command(176, (1, 6, 0)) == 1 and legacy.mode is Mode.POSCTL


def _stream(ap: Autopilot, seconds: float, thrust: float = 0.1) -> None:
    q = fr.q_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0]))
    for _ in range(int(round(seconds / ap.dt))):
        ap.on_attitude_target(q, thrust, 7)
        ap.step()


def test_px4_main_offboard_gate() -> None:
    """What PX4 main did on SITL (px4-offboard-facts.md): the switch is entered with no stream
    at all, arming needs a live one (0.05 s is enough), and disarmed it stays in OFFBOARD."""
    ap = Autopilot(SC)
    assert ap.command(176, (1, 6, 0)) == 0 and ap.mode is Mode.OFFBOARD
    for _ in range(int(3.0 / ap.dt)):          # disarmed, no stream: no failsafe
        ap.step()
    assert ap.mode is Mode.OFFBOARD and ap.counters.failsafes == 0
    assert ap.command(400, (1,)) == 1 and not ap.armed
    _stream(ap, 0.05)
    assert ap.command(400, (1,)) == 0 and ap.armed
    # armed, the stream stops: POSCTL (COM_OBL_RC_ACT 0) after COM_OF_LOSS_T
    last = ap.t
    while ap.mode is Mode.OFFBOARD and ap.t < last + 3.0:
        ap.step()
    assert ap.mode is Mode.POSCTL and 1.0 <= ap.t - last <= 1.0 + 2 * ap.dt


def test_legacy_gate_needs_a_second_of_stream() -> None:
    ap = Autopilot(SC, legacy_offboard_reject=True)
    _stream(ap, 0.5)
    assert ap.command(176, (1, 6, 0)) == 1 and ap.mode is Mode.POSCTL
    _stream(ap, 0.6)
    assert ap.command(176, (1, 6, 0)) == 0 and ap.mode is Mode.OFFBOARD


def test_arming_rules() -> None:
    ap = _airborne()
    assert ap.command(400, (0,)) == 1            # in-flight disarm refused
    assert ap.command(400, (0, 21196)) == 0 and not ap.armed  # forced
    ground = Autopilot(SC)
    assert ground.command(400, (1,)) == 0 and ground.armed
    assert ground.command(400, (0,)) == 0 and not ground.armed
    assert ground.command(31337, ()) == 3


def test_land_and_auto_disarm() -> None:
    ap = _airborne(3.0)
    assert ap.command(21, ()) == 0 and ap.mode is Mode.AUTO_LAND
    for _ in range(250 * 12):
        ap.step()
    assert ap.land.landed and not ap.armed
    assert ap.true_state.pos_enu_m[2] == 0.0
    assert any(e.kind == "mock.disarmed" and "auto-disarm" in e["why"] for e in ap.counters.events)


def test_the_autopilot_wires_its_parameters_into_attitude_control() -> None:
    """The autopilot's attitude loop is the specification's AttitudeControl with PX4's MC_* parameters."""
    ap = _airborne(1.0)
    pr = ap.params
    gains = np.array([pr["MC_ROLL_P"], pr["MC_PITCH_P"], pr["MC_YAW_P"]])
    limits = np.deg2rad([pr["MC_ROLLRATE_MAX"], pr["MC_PITCHRATE_MAX"], pr["MC_YAWRATE_MAX"]])
    rng = np.random.default_rng(21)
    for _ in range(300):
        q, q_sp = rng.normal(size=4), rng.normal(size=4)
        q, q_sp = q / np.linalg.norm(q), q_sp / np.linalg.norm(q_sp)
        ap.plant.state.q_enu_flu = q
        np.testing.assert_allclose(ap.control.attitude_rates(ap.plant.state.q_enu_flu, q_sp),
                                   spec_attitude_rates(q, q_sp, pr["MC_YAW_WEIGHT"], gains, limits), atol=1e-12)


def test_the_frame_flips_are_the_matrix_product() -> None:
    # ENU/FLU attitudes to NED/FRD as T R B (T, B the signed permutations), and back
    rng = np.random.default_rng(4)
    for i in range(3000):
        q = rng.normal(size=4)
        if i % 2:
            q = np.array([np.cos(q[0]), 0.0, 0.0, np.sin(q[0])])  # yaw only
        q /= np.linalg.norm(q)
        got, want = fr.q_enu_flu_to_ned_frd(q), spec_flip(q)
        assert got[0] >= 0.0
        np.testing.assert_allclose(got * np.sign(got @ want), want, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(fr.quat_to_dcm(got), T_ENU_NED @ spec_dcm(q) @ B_FLU_FRD, atol=1e-12)
        back = fr.q_ned_frd_to_enu_flu(got)
        np.testing.assert_allclose(back * np.sign(back @ q), q, atol=1e-12)


def test_an_absurd_attitude_target_is_rejected_and_counted() -> None:
    ap = Autopilot(SC, seed=0)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    assert ap.on_attitude_target(level, 0.3, 7)
    kept = ap._sp
    bad = [(np.array([np.nan, 0.0, 0.0, 0.0]), 0.3), (np.array([np.inf, 0.0, 0.0, 0.0]), 0.3),
           (np.zeros(4), 0.3), (np.array([2.0, 0.0, 0.0, 0.0]), 0.3), (np.array([1.0, 0.0, 0.0]), 0.3),
           (None, 0.3), (level, float("nan")), (level, 1.5), (level, -0.1)]
    for i, (q, thrust) in enumerate(bad, start=1):
        assert not ap.on_attitude_target(q, thrust, 7), (q, thrust)
        assert ap.counters.setpoints_out_of_range == i
        assert ap._sp is kept  # never steers
    # a slightly unnormalized quaternion is normalized, a thrust within rounding of 1 clipped
    assert ap.on_attitude_target(np.array([1.02, 0.0, 0.0, 0.0]), 1.0 + 5e-7, 7)
    assert ap._sp is not None and ap._sp.thrust == 1.0
    np.testing.assert_allclose(np.linalg.norm(ap._sp.q_enu_flu), 1.0, rtol=1e-12)


def test_the_land_detector_times_and_states() -> None:
    from mock_vehicle.land_detector import LandDetector
    from mock_vehicle.px4_tables import LandedState

    det, dt = LandDetector(), 0.004
    assert det.landed and det.state is LandedState.ON_GROUND
    # lifting off: in the air once 5 cm up, TAKEOFF while AUTO.TAKEOFF flies
    assert det.update(0.0, False, False, 0.04, Mode.AUTO_TAKEOFF) is None and det.landed
    assert det.update(dt, False, False, 0.06, Mode.AUTO_TAKEOFF) is False and det.state is LandedState.TAKEOFF
    assert det.update(2 * dt, False, False, 3.0, Mode.OFFBOARD) is None and det.state is LandedState.IN_AIR
    assert det.update(3 * dt, False, False, 1.0, Mode.AUTO_LAND) is None and det.state is LandedState.LANDING
    # touching down: landed after 0.3 s on the ground at low thrust, not before
    t0 = 4 * dt
    det.update(t0, False, False, 0.0, Mode.AUTO_LAND)
    t = t0
    while det.update(t + dt, True, True, 0.0, Mode.AUTO_LAND) is None:
        t += dt
        assert det.state is LandedState.LANDING and t - t0 < 0.3 + 2 * dt
    assert det.landed and det.state is LandedState.ON_GROUND and t + dt - t0 == pytest.approx(0.3, abs=dt)
    assert det.on_ground_for(t0 + 1.0) == pytest.approx(1.0)
    # on the ground with high thrust (spinning up): not "grounded", the timer restarts
    det.update(t0 + 1.0, True, False, 0.0, Mode.POSCTL)
    assert det.landed and det.on_ground_for(t0 + 1.0) == 0.0
