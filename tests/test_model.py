import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from smpc_offboard.core.frames import euler_zxy_from_matrix, euler_zxy_from_quat, quat_zxy, rotation_zxy
from smpc_offboard.core.model import PredictionModel, QuadParams, dynamics_eq3, linearize_eq3, zoh

P = QuadParams()


def hover_point(p: QuadParams, psi: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """eq. (3)'s hover: at rest, level at yaw psi, the thrust carrying the weight."""
    x = np.zeros(12)
    x[8] = psi
    return x, np.array([p.hover_thrust_n, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5])
def test_hover_is_an_equilibrium(psi: float) -> None:
    x, u = hover_point(P, psi)
    np.testing.assert_allclose(dynamics_eq3(x, u, P), 0.0, atol=1e-12)


@pytest.mark.parametrize("psi", [0.0, 1.1])
def test_linearization_matches_finite_differences(psi: float) -> None:
    x0, u0 = hover_point(P, psi)
    a, b = linearize_eq3(P, psi)
    h = 1e-6
    a_fd = np.column_stack([(dynamics_eq3(x0 + h * e, u0, P) - dynamics_eq3(x0 - h * e, u0, P)) / (2 * h)
                            for e in np.eye(12)])
    b_fd = np.column_stack([(dynamics_eq3(x0, u0 + h * e, P) - dynamics_eq3(x0, u0 - h * e, P)) / (2 * h)
                            for e in np.eye(4)])
    np.testing.assert_allclose(a, a_fd, atol=1e-6)
    np.testing.assert_allclose(b, b_fd, atol=1e-6)


def test_euler_zxy_round_trip_and_paper_thrust_direction() -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        phi, th, psi = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-3, 3)
        np.testing.assert_allclose(euler_zxy_from_matrix(rotation_zxy(phi, th, psi)), (phi, th, psi), atol=1e-9)
        # eq. (3)'s translational terms are R e3
        cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
        np.testing.assert_allclose(rotation_zxy(phi, th, psi)[:, 2],
                                   [cp * st + ct * sf * sp, sp * st - ct * sf * cp, cf * ct], atol=1e-12)


def test_scalar_quaternion_math_matches_scipy() -> None:
    """The step's closed-form quaternion <-> Z-X-Y Euler conversions (math, for speed) are
    scipy's intrinsic 'ZXY' rotation, both ways."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        phi, th, psi = rng.uniform(-1.4, 1.4), rng.uniform(-3.0, 3.0), rng.uniform(-3.1, 3.1)
        q = quat_zxy(phi, th, psi)                                     # (w, x, y, z)
        ref = Rotation.from_euler("ZXY", [psi, phi, th])
        x, y, z, w = ref.as_quat()
        assert abs(abs(float(q @ np.array([w, x, y, z]))) - 1.0) < 1e-12   # same rotation, either sign
        assert q[0] >= 0.0
        np.testing.assert_allclose(rotation_zxy(phi, th, psi), ref.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(euler_zxy_from_quat(q), (phi, th, psi), atol=1e-9)
        np.testing.assert_allclose(euler_zxy_from_quat(q), euler_zxy_from_matrix(ref.as_matrix()), atol=1e-9)


def test_zoh_of_double_integrator() -> None:
    a = np.array([[0.0, 1.0], [0.0, 0.0]])
    b = np.array([[0.0], [1.0]])
    ad, bd = zoh(a, b, 0.1)
    np.testing.assert_allclose(ad, [[1, 0.1], [0, 1]], atol=1e-12)
    np.testing.assert_allclose(bd, [[0.005], [0.1]], atol=1e-12)


def test_attitude_model_lag_and_tilt_coupling() -> None:
    m = PredictionModel("attitude", P, 0.2, 0.2)
    a, b = m.continuous(0.0)
    assert a[6, 6] == pytest.approx(-5.0) and b[6, 0] == pytest.approx(5.0)
    assert a[3, 7] == pytest.approx(9.80665)   # pitch accelerates east at yaw 0
    assert a[4, 6] == pytest.approx(-9.80665)  # positive roll (FLU) accelerates south
    a90, _ = m.continuous(np.pi / 2)
    assert a90[4, 7] == pytest.approx(9.80665)  # facing north, pitch accelerates north


def test_reference_feedforward_balances_drag() -> None:
    m = PredictionModel("attitude", P)
    att, u = m.reference(np.zeros((1, 3)), np.array([[3.0, 0.0, 0.0]]), 0.0)
    a, b = m.continuous(0.0)
    x = np.zeros(8)
    x[3], x[6:8] = 3.0, att[0]
    np.testing.assert_allclose((a @ x + b @ u[0])[3:8], 0.0, atol=1e-12)
