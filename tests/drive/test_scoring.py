"""Hand-built cases for the PDM score (NAVSIM v1) and the driving score (Bench2Drive).

The world of every case: a straight two-lane road along x (drivable y in [-4, 4]; the
ego's lane y in [-4, 0], the other [0, 4]), the route on the ego's lane centre y = -2.
The ego is a 4 m x 2 m box driving +x; states every 0.1 s. Expected values are worked
out in each test's comments.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import LineString, box

from resworld_drive import scoring as S

DT = 0.1
LANE_Y = -2.0


def road(drivable=None, route=None) -> S.MapView:
    return S.MapView(
        drivable=box(-50, -4, 200, 4) if drivable is None else drivable,
        lanes=[box(-50, -4, 200, 0), box(-50, 0, 200, 4)],
        route=LineString([(0, LANE_Y), (100, LANE_Y)]) if route is None else route,
    )


def straight(n: int, x0: float = 0.0, v: float = 10.0, a: float = 0.0, y: float = LANE_Y) -> S.EgoTrajectory:
    t = np.arange(n) * DT
    x = x0 + v * t + 0.5 * a * t * t
    return S.EgoTrajectory(t, np.column_stack([x, np.full(n, y)]), np.zeros(n), v + a * t, 4.0, 2.0)


def tracks(n: int, *agents: dict) -> S.AgentTracks:
    """Agents of 4 m x 2 m heading +x: ``x``/``y`` (n,) or scalars, ``speed``, ``kind``."""
    boxes = np.zeros((n, len(agents), 5))
    speed = np.zeros((n, len(agents)))
    for i, ag in enumerate(agents):
        boxes[:, i, 0] = ag["x"]
        boxes[:, i, 1] = ag.get("y", LANE_Y)
        boxes[:, i, 2:4] = (4.0, 2.0)
        speed[:, i] = ag.get("speed", 0.0)
    kind = np.array([ag.get("kind", S.KIND_VEHICLE) for ag in agents], np.int8)
    return S.AgentTracks(boxes, np.ones((n, len(agents)), bool), speed, kind)


# ---------------------------------------------------------------- boxes


def test_box_polygon_corners_start_with_the_front_edge():
    # heading north: front is +y, left is -x; corners FL, RL, RR, FR
    poly = S.box_polygon(0.0, 0.0, 4.0, 2.0, math.pi / 2)
    coords = np.array(poly.exterior.coords)[:4]
    np.testing.assert_allclose(coords, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    assert poly.area == pytest.approx(8.0)
    many = S.box_polygons(np.array([[0, 0, 4, 2, 0], [10, 0, 2, 2, 0]], float))
    assert [p.area for p in many] == pytest.approx([8.0, 4.0])


# ---------------------------------------------------------------- no at-fault collision


def test_driving_into_a_parked_car_is_at_fault_nc_0():
    # ego front at 2 + 10 t meets the car's rear (15.5 - 2 = 13.5) first at t = 1.2 s
    n = 21
    nc, events = S.no_at_fault_collision(straight(n), tracks(n, {"x": 15.5}), road())
    assert nc == 0.0
    assert len(events) == 1
    ev = events[0]
    assert (ev.step, ev.agent, ev.collision_type, ev.at_fault) == (12, 0, S.STOPPED_TRACK, True)
    assert ev.time_s == pytest.approx(1.2)


def test_driving_into_a_static_object_is_nc_half():
    n = 21
    nc, events = S.no_at_fault_collision(straight(n), tracks(n, {"x": 15.5, "kind": S.KIND_STATIC}), road())
    assert nc == 0.5
    assert [e.at_fault for e in events] == [True]


def test_rear_ending_a_moving_leader_is_a_front_collision_nc_0():
    # leader rear 10.25 + 5 t, ego front 2 + 10 t: they meet after t = 1.65 s (step 17)
    n = 21
    t = np.arange(n) * DT
    nc, events = S.no_at_fault_collision(straight(n), tracks(n, {"x": 12.25 + 5 * t, "speed": 5.0}), road())
    assert nc == 0.0
    assert [(e.step, e.collision_type, e.at_fault) for e in events] == [(17, S.ACTIVE_FRONT, True)]


def test_being_rear_ended_while_stopped_is_not_at_fault():
    # the follower's front 7 + 10 t reaches the stopped ego's rear (18) after t = 1.1 s
    n = 21
    t = np.arange(n) * DT
    ego = straight(n, x0=20.0, v=0.0)
    agents = tracks(n, {"x": 5.0 + 10 * t, "speed": 10.0})
    nc, events = S.no_at_fault_collision(ego, agents, road())
    assert nc == 1.0
    assert [(e.collision_type, e.at_fault) for e in events] == [(S.STOPPED_EGO, False)]
    # the whole PDMS: a stopped ego has no TTC check, no progress against a reference
    # under 5 m (EP 1) and is comfortable: 1 * 1 * (5 + 5 + 2) / 12 = 1
    result = S.score_pdm(ego, agents, road(), reference_progress_m=0.0)
    assert (result.nc, result.dac, result.ttc, result.ep, result.comfort) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert result.pdms == pytest.approx(1.0)
    closed = S.score_closed_loop(ego, agents, road(), S.Signals.none(n), route_length_m=100.0)
    assert closed.infractions == ()


def _side_swipe(ego_y: float, agent_y0: float) -> tuple[float, list[S.Collision]]:
    # the agent runs beside the ego, 1 m behind its centre (so not on its front edge,
    # 117 deg off its heading: not behind), drifting towards it at 0.9 m/s; its near
    # side reaches the ego's side after 0.556 s, first overlapping at step 6
    n = 11
    t = np.arange(n) * DT
    ego = straight(n, y=ego_y)
    agents = tracks(n, {"x": 10 * t - 1.0, "y": agent_y0 - 0.9 * t, "speed": 10.0})
    return S.no_at_fault_collision(ego, agents, road())


def test_lateral_hit_while_straddling_two_lanes_is_at_fault():
    # ego centre on the lane divide (corners at y = +-1 in two lanes, neither holds all)
    nc, events = _side_swipe(ego_y=0.0, agent_y0=2.5)
    assert nc == 0.0
    assert [(e.step, e.collision_type, e.at_fault) for e in events] == [(6, S.ACTIVE_LATERAL, True)]


def test_lateral_hit_in_its_own_lane_is_not_at_fault():
    nc, events = _side_swipe(ego_y=LANE_Y, agent_y0=0.5)
    assert nc == 1.0
    assert [(e.step, e.collision_type, e.at_fault) for e in events] == [(6, S.ACTIVE_LATERAL, False)]


def test_contact_already_present_at_the_first_step_is_ignored():
    # a parked car overlapping the ego's front at step 0: ignored by NC and by TTC
    # (which would otherwise see it straight ahead)
    n = 11
    agents = tracks(n, {"x": 3.0})
    nc, events = S.no_at_fault_collision(straight(n), agents, road())
    assert (nc, events) == (1.0, [])
    assert S.time_to_collision(straight(n), agents, road()) == 1.0


# ---------------------------------------------------------------- drivable area, progress


def test_leaving_the_road_fails_dac_and_removes_the_off_road_share_from_completion():
    # the road has a 20 m gap (60 < x < 80); the ego drives 0 -> 100 m at 1 m per step
    n = 101
    mv = road(drivable=box(-50, -4, 60, 4).union(box(80, -4, 200, 4)))
    ego = straight(n)
    assert S.drivable_area_compliance(ego, mv) == 0.0
    assert S.drivable_area_compliance(ego, road()) == 1.0
    # completed (100 of 100 m, at the end) = 1, minus the 20 steps whose centre path is
    # off the road (midpoints 60.5 ... 79.5): 1 - 20 / 100
    assert S.route_completion(ego, mv, 100.0) == pytest.approx(0.8)
    result = S.score_closed_loop(ego, tracks(n), mv, S.Signals.none(n), 100.0)
    assert result.off_road_m == pytest.approx(20.0)
    assert result.route_completed and not result.success
    assert result.driving_score == pytest.approx(0.8)
    assert S.score_pdm(ego, tracks(n), mv, 0.0).pdms == 0.0  # DAC multiplies everything


def test_progress_follows_a_route_that_passes_the_same_place_twice():
    # a loop round a 20 m x 10 m block and the first side again: 80 m in all; the last
    # 20 m lie on the first 20 m, where a plain nearest-point projection would fall back
    route = LineString([(0, 0), (20, 0), (20, 10), (0, 10), (0, 0), (20, 0)])
    s = np.arange(0.0, 80.5, 0.5)
    xy = np.array([route.interpolate(v).coords[0] for v in s])
    assert S.progress_along(route, xy) == pytest.approx(80.0)
    # the same place on the second visit, told by the arc length at the start
    assert S.progress_along(route, np.array([[5.0, 0.0], [6.0, 0.0]]), start_s=65.0) == pytest.approx(1.0)
    # an L-shaped route: 1 m in at the start, 5 m up the second leg at the end
    bend = LineString([(0, 0), (10, 0), (10, 10)])
    assert S.progress_along(bend, np.array([[1.0, 0.5], [10.5, 5.0]])) == pytest.approx(14.0)


def test_ego_progress_normalisation():
    assert S.ego_progress(20.0, 40.0) == pytest.approx(0.5)
    assert S.ego_progress(50.0, 40.0) == 1.0  # clipped
    assert S.ego_progress(-3.0, 40.0) == 0.0
    assert S.ego_progress(2.0, 4.0) == 1.0  # reference under 5 m
    assert S.ego_progress(2.0, 5.0) == 1.0  # NAVSIM normalises only above 5 m
    assert S.ego_progress(2.0, 5.5) == pytest.approx(2.0 / 5.5)


def test_pdms_worked_example_with_half_progress():
    # 21 states at 10 m/s: 20 m of progress against a 40 m reference: EP = 0.5;
    # PDMS = 1 * 1 * (5 * 1 + 5 * 0.5 + 2 * 1) / 12 = 9.5 / 12
    n = 21
    result = S.score_pdm(straight(n), tracks(n), road(), reference_progress_m=40.0)
    assert result.progress_m == pytest.approx(20.0)
    assert (result.nc, result.dac, result.ttc, result.comfort) == (1.0, 1.0, 1.0, 1.0)
    assert result.ep == pytest.approx(0.5)
    assert result.pdms == pytest.approx(9.5 / 12)


def test_pdms_worked_example_with_a_static_object():
    # the static object ahead (rear at 13.5 m): NC 0.5; it is inside the 0.9 s
    # projection already at step 3 (front 5 m + 9 m > 13.5 m): TTC 0; progress 20 m
    # weighted by NC: 10 m of a 40 m reference: EP 0.25; comfortable (constant speed):
    # PDMS = 0.5 * 1 * (5 * 0 + 5 * 0.25 + 2 * 1) / 12
    n = 21
    result = S.score_pdm(straight(n), tracks(n, {"x": 15.5, "kind": S.KIND_STATIC}), road(), 40.0)
    assert (result.nc, result.dac, result.ttc, result.comfort) == (0.5, 1.0, 0.0, 1.0)
    assert result.ep == pytest.approx(0.25)
    assert result.ttc_time_s == pytest.approx(0.3)
    assert result.pdms == pytest.approx(0.5 * 3.25 / 12)


def test_reference_progress_weights_progress_by_the_multipliers():
    # 20 m each: into the static object on the lane (NC 0.5: 10 m), past it in the
    # other lane (20 m), off the road with corners at y = 4.5 (DAC 0: 0 m)
    n = 21
    agents = tracks(n, {"x": 15.5, "kind": S.KIND_STATIC})
    hitting, other_lane, off_road = straight(n), straight(n, y=2.0), straight(n, y=3.5)
    assert S.reference_progress([hitting], agents, road()) == pytest.approx(10.0)
    assert S.reference_progress([hitting, other_lane], agents, road()) == pytest.approx(20.0)
    assert S.reference_progress([other_lane, hitting], agents, road()) == pytest.approx(20.0)
    assert S.reference_progress([off_road], agents, road()) == 0.0
    assert S.reference_progress([], agents, road()) == 0.0


def test_pdm_score_formula():
    assert S.pdm_score(1, 1, 1, 1, 1) == pytest.approx(1.0)
    assert S.pdm_score(1, 1, 0, 0.5, 1) == pytest.approx((0 + 2.5 + 2) / 12)
    assert S.pdm_score(0.5, 1, 1, 1, 0) == pytest.approx(0.5 * 10 / 12)
    assert S.pdm_score(1, 0, 1, 1, 1) == 0.0


# ---------------------------------------------------------------- time to collision


def test_ttc_zero_when_closing_on_a_stopped_car_within_a_second():
    # ego front at 2 m, stopped car's rear at 10 m: the 0.9 s projection (9 m) reaches
    # it at step 0, although the three states never touch it (NC 1)
    n = 3
    agents = tracks(n, {"x": 12.0})
    assert S.time_to_collision(straight(n), agents, road()) == 0.0
    assert S.no_at_fault_collision(straight(n), agents, road())[0] == 1.0


def test_ttc_one_when_the_stopped_car_is_far():
    # rear at 28 m; the furthest projection reaches 4 + 9 = 13 m
    n = 3
    assert S.time_to_collision(straight(n), tracks(n, {"x": 30.0}), road()) == 1.0


def test_ttc_ignores_an_agent_behind_in_its_own_lane():
    # a car 4.5 m behind at 12 m/s: at step 0 the 0.3 s projection (ego centre 3 m, the
    # car's -0.9 m) overlaps it, but the car is behind the ego (180 deg) and the ego is
    # in one lane, so it is not counted and, as in NAVSIM, ignored from then on (its
    # later projections, ahead of the ego, do not count either); the states never touch
    n = 3
    t = np.arange(n) * DT
    agents = tracks(n, {"x": -4.5 + 12 * t, "speed": 12.0})
    assert S.time_to_collision(straight(n), agents, road()) == 1.0
    assert S.no_at_fault_collision(straight(n), agents, road()) == (1.0, [])


# ---------------------------------------------------------------- comfort


def test_braking_harder_than_the_bound_is_uncomfortable():
    # speed 12 - 5 t: longitudinal acceleration -5 < -4.05 m/s^2, nothing else moves
    ego = straight(21, v=12.0, a=-5.0)
    np.testing.assert_allclose(S.comfort_signals(ego)["lon_acceleration"], -5.0, atol=1e-6)
    assert S.comfort_failures(ego) == ("lon_acceleration",)
    assert S.comfort(ego) == 0.0


def test_gentle_braking_is_comfortable():
    ego = straight(21, v=12.0, a=-2.0)
    assert S.comfort_failures(ego) == ()
    assert S.comfort(ego) == 1.0


def test_yaw_rate_bound():
    # heading turning at w rad/s at 2 m/s: yaw rate w, lateral acceleration 2 w
    t = np.arange(21) * DT
    for rate, expected in ((1.0, ("yaw_rate",)), (0.5, ())):
        ego = S.EgoTrajectory(t, np.column_stack([2 * t, np.zeros(21)]), rate * t, np.full(21, 2.0), 4.0, 2.0)
        np.testing.assert_allclose(S.comfort_signals(ego)["yaw_rate"], rate, atol=1e-6)
        assert S.comfort_failures(ego) == expected


# ---------------------------------------------------------------- driving score


def _stop_line_case(red: np.ndarray) -> S.ClosedLoopResult:
    # ego from x = 0.25 at 1 m per step; the stop line at x = 50 is crossed between
    # steps 49 (49.25 m) and 50 (50.25 m); 80 of the route's 100 m driven
    n = 81
    route = LineString([(0.25, LANE_Y), (100.25, LANE_Y)])
    signals = S.Signals([LineString([(50, -4), (50, 0)])], red.reshape(n, 1))
    return S.score_closed_loop(straight(n, x0=0.25), tracks(n), road(route=route), signals, route_length_m=100.0)


def test_running_a_red_light_is_one_infraction():
    n = 81
    result = _stop_line_case(np.ones(n, bool))
    assert [(i.kind, i.step, i.stop_line) for i in result.infractions] == [("red_light", 50, 0)]
    assert result.infractions[0].time_s == pytest.approx(5.0)
    assert result.route_completion == pytest.approx(0.8)
    assert result.penalty == pytest.approx(0.7)
    assert result.driving_score == pytest.approx(0.8 * 0.7)
    assert not result.success


def test_crossing_on_green_is_no_infraction():
    n = 81
    assert _stop_line_case(np.zeros(n, bool)).infractions == ()
    # red only from the step after the crossing: still green when crossed
    late = np.zeros(n, bool)
    late[51:] = True
    result = _stop_line_case(late)
    assert result.infractions == ()
    assert result.driving_score == pytest.approx(0.8)
    # red until the step before, green at the step that ends the crossing: not run
    early = np.ones(n, bool)
    early[50:] = False
    assert _stop_line_case(early).infractions == ()


def test_a_centre_landing_on_the_stop_line_runs_it_once():
    # the centre is exactly on the line (x = 10) at step 10: the paths of steps 9 -> 10
    # and 10 -> 11 both touch it, but the light just run is not run again
    n = 21
    signals = S.Signals([LineString([(10, -4), (10, 0)])], np.ones((n, 1), bool))
    found = S.infractions(straight(n), tracks(n), road(), signals)
    assert [(i.kind, i.step) for i in found] == [("red_light", 10)]


def test_two_vehicle_collisions_multiply_penalties():
    # two parked cars on the route, driven through: one infraction each, 0.6 * 0.6;
    # the route is completed (100 of 100 m), so DS = 1 * 0.36
    n = 101
    agents = tracks(n, {"x": 20.5}, {"x": 60.5})
    result = S.score_closed_loop(straight(n), agents, road(), S.Signals.none(n), route_length_m=100.0)
    assert [(i.kind, i.agent) for i in result.infractions] == [("collision_vehicle", 0), ("collision_vehicle", 1)]
    assert result.route_completion == 1.0 and result.route_completed
    assert result.penalty == pytest.approx(0.36)
    assert result.driving_score == pytest.approx(0.36)
    assert result.counts()["collision_vehicle"] == 2


def test_driving_score_products():
    vehicle = S.Infraction("collision_vehicle", 1.0, (0.0, 0.0), 0)
    pedestrian = S.Infraction("collision_pedestrian", 2.0, (0.0, 0.0), 1)
    red = S.Infraction("red_light", 3.0, (0.0, 0.0), None)
    assert S.driving_score(1.0, [vehicle, vehicle]) == pytest.approx(0.36)
    assert S.driving_score(0.5, [pedestrian, red]) == pytest.approx(0.5 * 0.5 * 0.7)
    assert S.driving_score(0.9, []) == pytest.approx(0.9)


def test_the_same_agent_hit_again_within_5_s_is_one_infraction():
    # a parked car at 20.5 m until step 25, then (logged) at 40.5 m: two contacts, 2 s
    # apart (steps 17 and 37), both at fault, one infraction
    n = 51
    x = np.where(np.arange(n) <= 25, 20.5, 40.5)
    agents = tracks(n, {"x": x})
    _, events = S.no_at_fault_collision(straight(n), agents, road())
    assert [(e.step, e.at_fault) for e in events] == [(17, True), (37, True)]
    found = S.infractions(straight(n), agents, road(), S.Signals.none(n))
    assert [(i.kind, i.step) for i in found] == [("collision_vehicle", 17)]


def test_a_pedestrian_hit_costs_half():
    n = 31
    agents = tracks(n, {"x": 15.5, "kind": S.KIND_PEDESTRIAN})
    found = S.infractions(straight(n), agents, road(), S.Signals.none(n))
    assert [i.kind for i in found] == ["collision_pedestrian"]
    assert S.driving_score(1.0, found) == pytest.approx(0.5)


# ---------------------------------------------------------------- malformed inputs


def test_bad_shapes_raise_value_error_naming_the_field():
    t = np.arange(5) * DT
    with pytest.raises(ValueError, match=r"EgoTrajectory\.xy"):
        S.EgoTrajectory(t, np.zeros((4, 2)), np.zeros(5), np.zeros(5), 4.0, 2.0)
    with pytest.raises(ValueError, match=r"EgoTrajectory\.heading"):
        S.EgoTrajectory(t, np.zeros((5, 2)), np.zeros(4), np.zeros(5), 4.0, 2.0)
    with pytest.raises(ValueError, match=r"EgoTrajectory\.speed"):
        S.EgoTrajectory(t, np.zeros((5, 2)), np.zeros(5), np.array([0, 1, np.nan, 1, 1.0]), 4.0, 2.0)
    with pytest.raises(ValueError, match=r"EgoTrajectory\.time_s"):
        S.EgoTrajectory(t[::-1], np.zeros((5, 2)), np.zeros(5), np.zeros(5), 4.0, 2.0)
    with pytest.raises(ValueError, match=r"EgoTrajectory\.length"):
        S.EgoTrajectory(t, np.zeros((5, 2)), np.zeros(5), np.zeros(5), 0.0, 2.0)
    with pytest.raises(ValueError, match=r"AgentTracks\.boxes"):
        S.AgentTracks(np.zeros((5, 2, 4)), np.ones((5, 2), bool), np.zeros((5, 2)), np.zeros(2, np.int8))
    with pytest.raises(ValueError, match=r"AgentTracks\.valid"):
        S.AgentTracks(np.zeros((5, 2, 5)), np.ones((5, 3), bool), np.zeros((5, 2)), np.zeros(2, np.int8))
    with pytest.raises(ValueError, match=r"AgentTracks\.kind"):
        S.AgentTracks(np.ones((5, 1, 5)), np.ones((5, 1), bool), np.zeros((5, 1)), np.array([7], np.int8))
    boxes = np.ones((5, 1, 5))
    boxes[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"AgentTracks\.boxes"):
        S.AgentTracks(boxes, np.ones((5, 1), bool), np.zeros((5, 1)), np.zeros(1, np.int8))
    # NaN where the agent is not valid is fine
    valid = np.ones((5, 1), bool)
    valid[2, 0] = False
    S.AgentTracks(boxes, valid, np.zeros((5, 1)), np.zeros(1, np.int8))
    with pytest.raises(ValueError, match=r"Signals\.red"):
        S.Signals([LineString([(0, 0), (0, 1)])], np.zeros((5, 2), bool))
    with pytest.raises(ValueError, match=r"MapView\.drivable"):
        S.MapView(LineString([(0, 0), (1, 0)]), [], LineString([(0, 0), (1, 0)]))
    with pytest.raises(ValueError, match=r"MapView\.route"):
        S.MapView(box(0, 0, 1, 1), [], LineString())
    with pytest.raises(ValueError, match=r"AgentTracks\.boxes"):
        S.no_at_fault_collision(straight(5), tracks(4), road())
    with pytest.raises(ValueError, match=r"Signals\.red"):
        S.score_closed_loop(straight(5), tracks(5), road(), S.Signals.none(4), 100.0)
    with pytest.raises(ValueError, match=r"\bnc\b"):
        S.pdm_score(1.5, 1, 1, 1, 1)
    with pytest.raises(ValueError, match=r"route_length_m"):
        S.route_completion(straight(5), road(), 0.0)
    with pytest.raises(ValueError, match=r"infractions\[0\]\.kind"):
        S.driving_score(1.0, [S.Infraction("speeding", 0.0, (0.0, 0.0), None)])
    with pytest.raises(ValueError, match=r"reference_progress_m"):
        S.score_pdm(straight(5), tracks(5), road(), float("nan"))
