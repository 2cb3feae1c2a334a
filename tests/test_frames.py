import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from smpc_offboard.core import frames

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
quat = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(
    lambda q: np.linalg.norm(q) > 0.1)


def test_vectors_known() -> None:
    np.testing.assert_allclose(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(frames.local_ned_to_world_enu([1.0, 2.0, -3.0], [10, 20, 0]),
                               [12.0, 21.0, 3.0])


def test_level_east_facing_is_px4_yaw_90() -> None:
    # ENU yaw 0 (facing east, level) is PX4's yaw +90 deg: q_ned_frd = (0.707, 0, 0, 0.707).
    q = frames.q_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


def test_px4_checked_pitch_case_moves_north() -> None:
    # Checked on PX4 SITL: (0.996, 0, -0.087, 0) pitched nose down and flew north.
    q_enu = frames.q_ned_frd_to_enu_flu([0.996, 0.0, -0.087, 0.0])
    thrust_dir = frames.body_z_enu(q_enu)
    assert thrust_dir[1] > 0.15 and abs(thrust_dir[0]) < 1e-9 and thrust_dir[2] > 0.95
    nose = Rotation.from_quat(frames.wxyz_to_xyzw(q_enu)).apply([1.0, 0, 0])
    assert nose[1] > 0.98 and nose[2] < -0.15  # facing north, nose down


def test_px4_checked_roll_case_moves_east() -> None:
    r = Rotation.from_euler("x", np.deg2rad(10))  # FRD roll +10 deg in NED at PX4 yaw 0
    q_enu = frames.q_ned_frd_to_enu_flu(frames.xyzw_to_wxyz(r.as_quat()))
    thrust_dir = frames.body_z_enu(q_enu)
    assert thrust_dir[0] > 0.17  # pushes east


def test_yaw_conversion() -> None:
    assert abs(frames.yaw_enu_to_ned(0.0) - np.pi / 2) < 1e-12
    assert abs(frames.yaw_enu_to_ned(np.pi / 2)) < 1e-12
    assert abs(frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(0.3)) - 0.3) < 1e-12


@settings(max_examples=200, deadline=None)
@given(vec3)
def test_vector_round_trip(v: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)


@settings(max_examples=200, deadline=None)
@given(quat, vec3)
def test_quaternion_round_trip_and_consistency(q: tuple, v: tuple) -> None:
    q = np.asarray(q) / np.linalg.norm(q)
    back = frames.q_ned_frd_to_enu_flu(frames.q_enu_flu_to_ned_frd(q))
    assert min(np.linalg.norm(back - q), np.linalg.norm(back + q)) < 1e-9
    # Rotating an FLU vector to ENU must agree with FRD -> NED through the converted q.
    r_enu = frames.rotation_from_wxyz(q)
    r_ned = frames.rotation_from_wxyz(frames.q_enu_flu_to_ned_frd(q))
    np.testing.assert_allclose(frames.enu_to_ned(r_enu.apply(v)),
                               r_ned.apply(frames.flu_to_frd(v)), atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(quat)
def test_closed_form_attitude_flip_is_scipys_composition(q: tuple) -> None:
    """The closed-form NED/FRD <-> ENU/FLU quaternion is R(NED<-ENU) * q * R(FLU<-FRD)."""
    q = np.asarray(q) / np.linalg.norm(q)
    r_ned_enu = Rotation.from_matrix([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    r_flu_frd = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
    ref = (r_ned_enu * frames.rotation_from_wxyz(q) * r_flu_frd).as_matrix()
    np.testing.assert_allclose(frames.rotation_from_wxyz(frames.q_enu_flu_to_ned_frd(q)).as_matrix(), ref, atol=1e-12)
    assert frames.q_enu_flu_to_ned_frd(q)[0] >= 0.0


def test_the_closed_form_flip_is_the_rotation_product() -> None:
    """frames._flip_attitude's closed form against the product R(NED<-ENU) R(q) R(FLU<-FRD)
    of scipy's rotations, on 20,000 seeded attitudes (the same rotation, w >= 0)."""
    from scipy.spatial.transform import Rotation

    enu_to_ned = Rotation.from_matrix([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    flu_to_frd = Rotation.from_matrix(np.diag([1.0, -1.0, -1.0]))
    rng = np.random.default_rng(20261219)
    for q in rng.normal(size=(20000, 4)):
        want = (enu_to_ned * Rotation.from_quat([q[1], q[2], q[3], q[0]]) * flu_to_frd).as_quat()
        want = np.array([want[3], want[0], want[1], want[2]])
        want = want if want[0] >= 0 else -want
        np.testing.assert_allclose(frames._flip_attitude(q), want, atol=1e-12)
    for bad in (np.zeros(4), np.full(4, np.nan), np.zeros(3)):
        with pytest.raises(ValueError, match="not a quaternion"):
            frames._flip_attitude(bad)
