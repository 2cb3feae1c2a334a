import numpy as np
import pytest

from smpc_offboard.contracts.scenario import MissionSpec
from smpc_offboard.core.missions import Mission

START = np.array([0.0, 0.0, 0.0])


def test_line_takes_off_first_then_cruises_then_holds() -> None:
    m = Mission(MissionSpec(kind="line", waypoints_enu_m=((0.0, 0.0, 5.0), (30.0, 0.0, 5.0)), speed_m_s=3.0,
                            takeoff_speed_m_s=1.0), START)
    assert m.takeoff_end_s == pytest.approx(5.0)
    assert m.duration_s == pytest.approx(15.0)
    r = m.sample(np.array([2.0, 5.0 + 5.0, 40.0]))
    np.testing.assert_allclose(r.pos_enu_m, [[0, 0, 2], [15, 0, 5], [30, 0, 5]], atol=1e-9)
    np.testing.assert_allclose(r.vel_enu_m_s, [[0, 0, 1], [3, 0, 0], [0, 0, 0]], atol=1e-9)
    np.testing.assert_allclose(m.direction_xy(1.0), [1.0, 0.0])  # the climb looks ahead
    assert m.project([10.0, 2.0, 5.0], 8.0) == pytest.approx(5.0 + 10.0 / 3.0)
    assert m.at_goal([30.2, 0.0, 5.0]) and not m.at_goal([28.0, 0.0, 5.0])


def test_waypoints_corner_and_transfer_leg() -> None:
    m = Mission(MissionSpec(kind="waypoints", waypoints_enu_m=((5.0, 0.0, 4.0), (5.0, 10.0, 4.0), (0.0, 10.0, 4.0)),
                            speed_m_s=2.0, takeoff_speed_m_s=2.0), START)
    # climb 4 m, transfer 5 m, then 10 + 5 m at 2 m/s
    assert m.duration_s == pytest.approx((4 + 5 + 10 + 5) / 2.0)
    np.testing.assert_allclose(m.goal_enu_m, [0.0, 10.0, 4.0])
    t_corner = (4 + 5 + 10) / 2.0
    np.testing.assert_allclose(m.sample(np.array([t_corner])).pos_enu_m[0], [5.0, 10.0, 4.0], atol=1e-9)
    np.testing.assert_allclose(m.direction_xy(t_corner + 0.5), [-1.0, 0.0], atol=1e-9)


def test_polynomial_and_helix_paths() -> None:
    poly = Mission(MissionSpec(kind="polynomial", poly_x=(0.0, 20.0), poly_y=(0.0, 0.0, 5.0), poly_z=(3.0,),
                               speed_m_s=2.0), START)
    pts = poly.points[poly.times >= poly.takeoff_end_s]
    np.testing.assert_allclose(pts[-1], [20.0, 5.0, 3.0], atol=1e-6)
    s = pts[:, 0] / 20.0
    np.testing.assert_allclose(pts[:, 1], 5.0 * s ** 2, atol=1e-2)  # y = 5 s^2 along the path
    speeds = np.linalg.norm(poly.sample(np.linspace(poly.takeoff_end_s + 1, poly.duration_s - 1, 50)).vel_enu_m_s,
                            axis=1)
    np.testing.assert_allclose(speeds, 2.0, rtol=1e-6)  # constant cruise speed along the curve
    hel = Mission(MissionSpec(kind="helix", helix_center_enu_m=(0.0, 0.0, 5.0), helix_radius_m=4.0,
                              helix_climb_per_turn_m=2.0, helix_turns=1.5, speed_m_s=2.0), START)
    pts = hel.points[hel.times >= hel.takeoff_end_s + 1e-9]
    np.testing.assert_allclose(np.linalg.norm(pts[:, :2], axis=1), 4.0, atol=1e-3)
    assert pts[-1, 2] == pytest.approx(8.0)
