"""The guide path (core.control.guide): known geometry, waypoints inside obstacles, blocked
routes, the route kept against jitter, and the reference that follows it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from smpc_offboard.contracts.scenario import MissionSpec
from smpc_offboard.contracts.types import ObstaclePrediction
from smpc_offboard.core.control.config import ReferenceConfig
from smpc_offboard.core.control.guide import (
    GuideConfig,
    GuideObstacle,
    GuidePath,
    GuideRequest,
    free_point,
    inflated_obstacles,
    plan,
    shortest_leg,
)
from smpc_offboard.core.control.reference import MissionReference
from smpc_offboard.core.missions import Mission, TimedPath

LINE = MissionSpec(kind="line", waypoints_enu_m=((0.0, 0.0, 10.0), (40.0, 0.0, 10.0)), speed_m_s=3.0)
CORNER = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (20.0, 0.0, 10.0), (20.0, 20.0, 10.0)),
                     speed_m_s=3.0)


def _disk(oid: str, x: float, y: float, r: float) -> GuideObstacle:
    return GuideObstacle(oid, np.array([x, y]), r)


def _length(pts: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(pts[:, :2], axis=0).T)))


def test_the_shortest_leg_round_a_disk_is_tangent_arc_tangent() -> None:
    """From (-10, 0) to (10, 0) round a disk of radius 5 at the origin: two tangents of
    sqrt(100 - 25) and the arc between, 2 sqrt(75) + 5 (pi - 2 acos(5/10)) = 27.79 m; the
    polygon (12 sides, circumscribed) is a little longer, never shorter."""
    leg = shortest_leg(np.array([-10.0, 0.0]), np.array([10.0, 0.0]), [_disk("o", 0.0, 0.0, 5.0)], 12)
    assert leg is not None
    exact = 2 * math.sqrt(75.0) + 5.0 * (math.pi - 2 * math.acos(0.5))
    assert exact <= _length(leg) <= exact * 1.02
    assert np.all(np.hypot(*leg.T) >= 5.0 - 1e-9)                       # never inside
    free = shortest_leg(np.array([-10.0, 7.0]), np.array([10.0, 7.0]), [_disk("o", 0.0, 0.0, 5.0)], 12)
    assert free is not None and len(free) == 2                         # clear: straight


def test_a_waypoint_inside_an_obstacle_is_moved_to_the_nearest_free_point() -> None:
    p, hit = free_point(np.array([20.0, 1.0]), [_disk("o1", 20.0, 0.0, 4.0)])
    assert hit == "o1" and np.hypot(*(p - [20.0, 0.0])) == pytest.approx(4.004, abs=0.01)
    assert p[1] > 3.9                                                  # out the near side, radially
    same, none = free_point(np.array([0.0, 9.0]), [_disk("o1", 20.0, 0.0, 4.0)])
    assert none == "" and np.array_equal(same, [0.0, 9.0])


def test_the_guide_goes_round_a_corner_inside_an_obstacle() -> None:
    mission = Mission(CORNER, (0.0, 0.0, 10.0))
    req = GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), mission.takeoff_end_s, (_disk("c", 20.0, 0.0, 4.0),))
    g = plan(GuideConfig(), mission, req)
    assert g.detour and not g.blocked and not g.covered and g.moved == ("waypoint 1 out of c",)
    pts = g.path.points
    assert np.all(np.hypot(pts[:, 0] - 20.0, pts[:, 1]) >= 4.0 - 1e-6)
    np.testing.assert_allclose(pts[-1], [20.0, 20.0, 10.0], atol=1e-9)  # the goal, clear, reached
    # a cut corner: shorter than the mission's 40 m, and longer than the straight 28.3 m
    assert 28.3 < _length(pts) < 40.0


def test_a_covered_goal_and_a_closed_route_are_said() -> None:
    mission = Mission(LINE, (0.0, 0.0, 10.0))
    covered = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0,
                                                        (_disk("g", 40.0, 0.0, 3.0),)))
    assert covered.covered == "g" and not covered.blocked
    assert np.hypot(*(covered.path.points[-1, :2] - [40.0, 0.0])) == pytest.approx(3.003, abs=0.01)
    ring = tuple(_disk(f"r{i}", 8.0 * math.cos(a), 8.0 * math.sin(a), 3.5) for i, a in
                 enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False)))   # the vehicle walled in
    closed = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0, ring))
    assert closed.blocked.startswith("no way through") and closed.path.duration_s < 0.01


def test_inflation_keeps_the_chance_constraints_and_the_gap() -> None:
    """r + r_safe + Phi^-1(1 - delta) sigma + clearance for one alone; two whose edges are 6 m
    apart keep a 2 m strip (each grown by (6 - 2) / 2 = 2 m, not 2.15) when each side's back-off
    at the gap's delta fits (sigma 0.4 m: r_safe + 2.88 sigma = 1.65 m), and stay closed, their
    whole inflation, when it does not (sigma 1 m: 3.38 m a side, 8.8 m with the strip)."""
    cov = np.tile(np.eye(2), (30, 1, 1))
    alone = inflated_obstacles(GuideConfig(delta=0.0227501319, clearance_m=0.5),
                               [ObstaclePrediction("a", 2.0, np.tile([0.0, 0.0], (30, 1)), cov)], 0.5, 0.1, 2.0, 0.002)
    assert alone[0].radius_m == pytest.approx(2.0 + 0.5 + 2.0 + 0.5, abs=1e-6)

    def pair(c: np.ndarray) -> list[float]:
        return [o.radius_m for o in inflated_obstacles(
            GuideConfig(), [ObstaclePrediction("a", 2.0, np.tile([0.0, 0.0], (30, 1)), c),
                                              ObstaclePrediction("b", 2.0, np.tile([10.0, 0.0], (30, 1)), c)],
            0.5, 0.1, 2.0, 0.002)]
    assert pair(0.16 * cov) == pytest.approx([4.0, 4.0])
    assert pair(cov) == pytest.approx([2.0 + 0.5 + 2.878 + 0.5] * 2, abs=1e-3)  # delta 0.002
    moving = ObstaclePrediction("m", 1.0, np.array([[0.1 * k, 0.0] for k in range(30)]), 0.0 * cov)
    assert inflated_obstacles(GuideConfig(clearance_m=0.0), [moving], 0.5, 0.1)[0].radius_m == pytest.approx(
        1.0 + 0.5 + 1.0 * 1.5)   # 1 m/s for 1.5 s


def test_a_crossing_obstacle_is_passed_behind() -> None:
    """An obstacle 1 m below the line, 15 m ahead, crossing it upward at 1 m/s: as a disk where
    it is now, the shorter way round is above it, where it is going; swept along its way until
    the vehicle (3 m/s) could reach it, the guide passes below, behind it. An obstacle at
    0.2 m/s is not swept (its disk alone), and one parked is the same disk with or without."""
    cov = np.tile(0.01 * np.eye(2), (30, 1, 1))
    mission = Mission(LINE, (0.0, 0.0, 10.0))
    start = np.array([0.0, 0.0, 10.0])

    def crossing(speed: float) -> ObstaclePrediction:
        return ObstaclePrediction("x", 2.0, np.array([[15.0, -1.0 + speed * 0.1 * k] for k in range(30)]), cov)

    def y_at_15(obstacles: tuple[GuideObstacle, ...]) -> float:
        pts = plan(GuideConfig(), mission, GuideRequest(0.0, start, 0.0, obstacles)).path.points
        return float(np.interp(15.0, pts[:, 0], pts[:, 1]))

    cfg = GuideConfig()
    now = inflated_obstacles(cfg, [crossing(1.0)], 0.5, 0.1)
    ahead = inflated_obstacles(cfg, [crossing(1.0)], 0.5, 0.1, from_xy=start[:2], speed_m_s=3.0)
    assert len(now) == 1 and y_at_15(now) > now[0].radius_m - 1.0            # above: ahead of it
    assert len(ahead) > 1 and {o.obstacle_id for o in ahead} == {"x"}
    assert all(o.radius_m == now[0].radius_m for o in ahead)
    # swept to where it is when the vehicle could reach it: (d - R) / (3 m/s + its speed toward
    # the vehicle, 1/d m/s), at 1 m/s
    d = math.hypot(15.0, 1.0)
    reach = max(o.center_xy[1] for o in ahead) + 1.0
    assert reach == pytest.approx((d - now[0].radius_m) / (3.0 + 1.0 / d), rel=1e-6)
    assert y_at_15(ahead) < -1.0 - now[0].radius_m + 1e-6                     # below: behind it
    assert len(inflated_obstacles(cfg, [crossing(0.2)], 0.5, 0.1, from_xy=start[:2], speed_m_s=3.0)) == 1
    parked = inflated_obstacles(cfg, [crossing(0.0)], 0.5, 0.1, from_xy=start[:2], speed_m_s=3.0)
    assert len(parked) == 1 and parked[0].radius_m == inflated_obstacles(cfg, [crossing(0.0)], 0.5, 0.1)[0].radius_m


def test_the_sweep_ends_where_they_would_meet_and_at_4_s() -> None:
    """Head on: an obstacle 20 m ahead coming at 2 m/s, the vehicle going at 3 m/s: they meet
    (edge to vehicle) after (20 - R) / 5 s, and the chain's near edge is there, where the vehicle
    would be. Far off (60 m) and crossing at 1 m/s, the chain stops 4 m along its way. Every
    disk of a chain has the obstacle's id and radius, and neighbours overlap (spacing <= R/2)."""
    from smpc_offboard.core.control.guide import SWEEP_MAX_S, swept
    here = np.array([0.0, 0.0])
    head_on = swept(_disk("h", 20.0, 0.0, 4.0), np.array([-2.0, 0.0]), here, 3.0)
    meet_s = (20.0 - 4.0) / 5.0
    assert head_on[-1].center_xy[0] - 4.0 == pytest.approx(3.0 * meet_s)
    assert all(np.hypot(*o.center_xy) > o.radius_m for o in head_on)       # the vehicle stays outside
    far = swept(_disk("f", 60.0, 0.0, 4.0), np.array([0.0, 1.0]), here, 3.0)
    assert far[-1].center_xy[1] == pytest.approx(1.0 * SWEEP_MAX_S) and SWEEP_MAX_S == 4.0
    for chain in (head_on, far):
        assert {(o.obstacle_id, o.radius_m) for o in chain} == {(chain[0].obstacle_id, 4.0)}
        centers = np.vstack([[20.0, 0.0] if chain is head_on else [60.0, 0.0], *[o.center_xy for o in chain]])
        assert np.hypot(*np.diff(centers, axis=0).T).max() <= 0.5 * 4.0 + 1e-9


def test_a_jittering_obstacle_does_not_flip_the_route() -> None:
    """An obstacle on the line: the first guide passes it on one side; the same obstacle moved
    10 cm to that side makes the other side 1 % shorter: the route is kept."""
    mission = Mission(LINE, (0.0, 0.0, 10.0))
    first = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0,
                                                      (_disk("o", 20.0, 0.0, 5.0),)))
    side = math.copysign(1.0, float(first.path.points[len(first.path.points) // 2, 1]))
    jitter = (_disk("o", 20.0, 0.1 * side, 5.0),)
    fresh = plan(GuideConfig(), mission, GuideRequest(0.5, np.array([1.5, 0.0, 10.0]), 0.5, jitter))
    kept = plan(GuideConfig(), mission, GuideRequest(0.5, np.array([1.5, 0.0, 10.0]), 0.5, jitter), previous=first)
    assert np.sign(fresh.path.points[len(fresh.path.points) // 2, 1]) == -side        # alone it would flip
    assert np.sign(kept.path.points[len(kept.path.points) // 2, 1]) == side           # kept


def test_the_reference_follows_the_guide_and_keeps_its_lead() -> None:
    mission = Mission(LINE, (0.0, 0.0, 10.0))
    ref = MissionReference(ReferenceConfig(), mission, 0.1 * np.arange(31))
    p = np.array([0.0, 0.0, 10.0])
    for _ in range(60):
        r = ref.step(p, 0.02, 1.0)
        p = p + np.array([0.06, 0.0, 0.0])
    g = plan(GuideConfig(), mission, GuideRequest(1.2, p, r.progress_s, (_disk("o", 20.0, 0.0, 5.0),)))
    lead_before = float(r.pos_enu_m[0, 0] - p[0])
    ref.follow(g)
    r2 = ref.step(p, 0.02, 1.0)
    assert ref.guide is g and r2.pos_enu_m[0, 0] - p[0] == pytest.approx(lead_before + 0.06, abs=0.2)
    assert np.all(np.hypot(r2.pos_enu_m[:, 0] - 20.0, r2.pos_enu_m[:, 1]) >= 5.0 - 1e-6)
    assert r2.progress_s == pytest.approx(r.progress_s + 0.02, abs=0.05)     # the mission's progress goes on
    ref.follow(plan(GuideConfig(), mission, GuideRequest(1.3, p, r2.progress_s, ())))
    assert ref.guide is None                                                   # clear again: the mission


def test_a_corner_whose_free_point_is_a_dead_end_is_passed_by() -> None:
    """The corner (10, 0) lies in an obstacle whose only near free point is behind it (another
    obstacle beside): going there, the route would have to turn back; it passes by instead,
    on to the goal."""
    spec = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (10.0, 0.0, 10.0), (10.0, 20.0, 10.0)),
                       speed_m_s=3.0)
    mission = Mission(spec, (0.0, 0.0, 10.0))
    walls = (_disk("a", 10.0, 2.0, 4.0), _disk("b", 14.0, 8.0, 4.0))
    g = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0, walls))
    pts = g.path.points[:, :2]
    seg = np.diff(pts, axis=0)
    seg = seg[np.hypot(*seg.T) > 1e-6]
    cos = np.einsum("ij,ij->i", seg[:-1], seg[1:]) / (np.hypot(*seg[:-1].T) * np.hypot(*seg[1:].T))
    assert cos.min() > np.cos(np.radians(100.0))                     # never turns back
    assert g.moved == ("waypoint 1 inside a: passed by",)
    np.testing.assert_allclose(pts[-1], [10.0, 20.0], atol=1e-9)


def test_a_corner_passed_by_stays_passed_by_when_planned_again_on_the_way() -> None:
    """The dead-end corner again, planned afresh from where the guide has taken the vehicle a
    second later: the mission's own corner (from its waypoint before, not from the vehicle)
    still does not turn back, so the corner is still passed by, not flown to and back."""
    spec = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (10.0, 0.0, 10.0), (10.0, 20.0, 10.0)),
                       speed_m_s=3.0)
    mission = Mission(spec, (0.0, 0.0, 10.0))
    walls = (_disk("a", 10.0, 2.0, 4.0), _disk("b", 14.0, 8.0, 4.0))
    g0 = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0, walls))
    p = g0.path.sample(np.array([1.0])).pos_enu_m[0]
    progress = g0.mission_progress(1.0)
    assert progress is not None and np.hypot(*(p[:2] - [0.0, 0.0])) > 2.5      # on its way, off the mission
    g1 = plan(GuideConfig(), mission, GuideRequest(1.0, p, progress, walls))
    assert g1.moved == ("waypoint 1 inside a: passed by",)
    assert g1.path.duration_s < g0.path.duration_s - 0.9                    # the rest of the same way


def test_the_schedule_says_a_blocked_way_once_and_holds_after_its_time() -> None:
    from smpc_offboard.app.guiding import GuideSchedule
    from smpc_offboard.core.control.results import Diagnostics

    def diag(state: str) -> Diagnostics:
        return Diagnostics("ok", True, 1, 0.0, "none", 0, 0, 0, 0.0, 0.0, 0.0, 0.0, np.zeros(3), False, np.zeros(3),
                           guide=state)

    s = GuideSchedule(hold_after_s=10.0)
    evs, hold = s.watch(0.0, 0.0, diag("detour"))
    assert [e.kind for e in evs] == ["guide_detour"] and hold == ""
    evs, hold = s.watch(1.0, 1.0, diag("blocked: no way through to waypoint 2"))
    assert [e.kind for e in evs] == ["guide_blocked"] and hold == ""
    assert s.watch(5.0, 5.0, diag("blocked: no way through to waypoint 2")) == ([], "")
    evs, hold = s.watch(11.0, 11.0, diag("blocked: no way through to waypoint 2"))
    assert hold == "the way is blocked: no way through to waypoint 2 for 10 s"
    assert s.watch(12.0, 12.0, diag("detour"))[0] == []            # clear, but not for long yet
    evs, _ = s.watch(13.5, 13.5, diag("detour"))
    assert [e.kind for e in evs] == ["guide_clear"] and evs[0]["waited_s"] == pytest.approx(11.0)


def test_from_inside_an_inflated_disk_the_way_leaves_it_never_deeper() -> None:
    """The vehicle 1 m inside an obstacle's inflation (4 m from a centre of a 5 m disk): the
    way to a point on the far side goes round, never nearer the centre than it starts (a way
    that ignored the disk it starts in cut straight through the obstacle)."""
    disk = _disk("o", 0.0, 0.0, 5.0)
    leg = shortest_leg(np.array([-4.0, 0.0]), np.array([8.0, 0.0]), [disk], 12)
    assert leg is not None and len(leg) > 2
    seg = np.linspace(0.0, 1.0, 50)
    pts = np.vstack([a + seg[:, None] * (b - a) for a, b in zip(leg[:-1], leg[1:], strict=True)])
    assert np.hypot(*pts.T).min() >= 4.0 - 1e-6


def test_a_loops_sharp_corner_inside_an_obstacle_is_visited_not_skipped() -> None:
    """The mission turns back at (12, 0) toward a goal beside the start; the corner lies in an
    obstacle. Its free point is a turn back, but so is the mission's own corner: the route goes
    out to the obstacle's rim (passing it by would fly start -> goal, 1 m, and call the
    mission done)."""
    spec = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (12.0, 0.0, 10.0), (1.0, 1.0, 10.0)),
                       speed_m_s=3.0)
    mission = Mission(spec, (0.0, 0.0, 10.0))
    g = plan(GuideConfig(), mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0, (_disk("a", 13.0, 0.0, 4.0),)))
    assert g.moved == ("waypoint 1 out of a",)
    assert g.path.points[:, 0].max() == pytest.approx(9.0, abs=0.05)       # the rim nearest the corner
    assert g.path.duration_s * 3.0 == pytest.approx(9.0 + math.hypot(8.0, 1.0), abs=0.1)
    # the mission's progress along the guide reaches the corner's time only at the rim
    at_rim = 9.0 / 3.0
    assert g.mission_progress(at_rim - 0.2) < mission.waypoint_times_s[1] - 0.2
    assert g.mission_progress(g.path.duration_s) == pytest.approx(mission.duration_s, abs=1e-6)
    assert g.mission_progress(at_rim) == pytest.approx(mission.waypoint_times_s[1], abs=0.01)


def test_a_kept_guide_is_cut_on_its_own_leg_not_on_a_later_one_that_passes_near() -> None:
    """A narrow U (legs 4 m apart): a detour over an obstacle on the first leg comes nearer the
    third leg than the first. Replanned with the old guide kept, the mission's progress where
    the kept part ends is on the first leg (projected onto the whole mission it jumped to the
    third, and the U's end and its corners went missing)."""
    spec = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 10.0), (30.0, 0.0, 10.0), (30.0, 4.0, 10.0),
                                                        (0.0, 4.0, 10.0)), speed_m_s=3.0)
    mission = Mission(spec, (0.0, 0.0, 10.0))
    cfg = GuideConfig(lookahead_m=30.0)
    wall = (_disk("a", 15.0, -0.4, 3.0),)
    g0 = plan(cfg, mission, GuideRequest(0.0, np.array([0.0, 0.0, 10.0]), 0.0, wall))
    assert g0.detour and g0.path.points[:, 1].max() > 2.5                    # over the top, nearer y = 4
    g1 = plan(cfg, mission, GuideRequest(0.5, np.array([1.5, 0.0, 10.0]), 0.5, wall), previous=g0)
    assert g1.marks_progress_s is not None
    assert g1.marks_progress_s.max() == pytest.approx(0.5 + 30.0 / 3.0)       # the lookahead's end, no later
    assert np.hypot(*(g1.path.points[:, :2] - [30.0, 0.0]).T).min() < 0.05   # through the first corner
    np.testing.assert_allclose(g1.path.points[-1, :2], [30.0, 1.5], atol=0.05)  # on to the mission at 10.5 s


def test_marks_around_a_time_on_the_guide() -> None:
    g = GuidePath(0.0, TimedPath.at_speed(np.array([[0.0, 0.0, 1.0], [9.0, 0.0, 1.0]]), 3.0), 7.0, True,
                  marks_t_s=np.array([0.0, 1.0, 3.0]), marks_progress_s=np.array([2.0, 4.0, 7.0]))
    assert g.marks_around(0.5, 0.0) == (2.0, 4.0)
    assert g.marks_around(1.0, 0.0) == (4.0, 7.0)
    assert g.marks_around(5.0, 0.0) == (7.0, 7.0)
    bare = GuidePath(0.0, g.path, 7.0, True)
    assert bare.marks_around(0.5, 1.5) == (1.5, 7.0)
