"""The privileged reference planner: its PDM score, its signal and yield rules, its choice."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from resworld.geometry import planning_xy_to_ego
from resworld_data.world import RenderConfig, WorldConfig
from resworld_data.world.roads import TURN_LEFT
from resworld_drive import scoring
from resworld_drive.episode import EpisodeConfig, planner_input, run_pdm
from resworld_drive.reference import Proposal, ReferencePlanner, choose, make_proposals
from resworld_drive.types import EgoState, PlannerInput
from resworld_drive.vehicle import VehicleParams
from resworld_drive.world import EpisodeSpec, EpisodeWorld

SMALL = WorldConfig(grid_size=(3, 3), num_vehicles=12, num_parked=10, num_pedestrians=10)
TINY = RenderConfig(height=16, width=32)


@pytest.fixture(scope="module")
def world() -> EpisodeWorld:
    # seed 3: straight on at the first junction, a left turn at the second
    return EpisodeWorld.build(EpisodeSpec(seed=3, route_length_m=150.0, timeout_s=20.0, world=SMALL))


def _input_at(world: EpisodeWorld, s: float, speed: float) -> PlannerInput:
    """The privileged input of an ego centred on the route at arc length ``s`` (episode time 0)."""
    xy, heading = world.route.point_at(s)
    back = VehicleParams().centre_ahead_m
    state = EgoState(float(xy[0] - back * np.cos(heading)), float(xy[1] - back * np.sin(heading)), float(heading),
                     speed)
    return planner_input(world, world.traffic("non-reactive"), state, 0.0, 0, s, TINY, True, world.episode_id)


def _empty(inp: PlannerInput, red: bool) -> PlannerInput:
    """The same input with no agents and every light ``red`` (or none)."""
    view = inp.privileged
    assert view is not None
    view = replace(view, agent_boxes=np.zeros((0, 5)), agent_speed=np.zeros(0), agent_kind=np.zeros(0, np.int8),
                   red=np.full(len(view.red), red))
    return replace(inp, privileged=view)


def _final_route_s(world: EpisodeWorld, inp: PlannerInput, plan: np.ndarray) -> float:
    """Arc length along the route of the box centre at the plan's last waypoint."""
    pose = inp.ego_to_global
    end = pose[:2, :2] @ planning_xy_to_ego(plan[-1]) + pose[:2, 3]
    heading = np.arctan2(pose[1, 0], pose[0, 0])
    return world.route.project(end + VehicleParams().centre_ahead_m * np.array([np.cos(heading), np.sin(heading)]))


def test_reference_scores_pdms_over_0_9(world: EpisodeWorld) -> None:
    cases = run_pdm(world, ReferencePlanner(), EpisodeConfig(render=TINY), every=4)
    assert len(cases) >= 5
    pdms = np.array([c.result.pdms for c in cases])
    assert pdms.mean() >= 0.9, [c.result.as_row() for c in cases]
    assert all(c.result.nc == 1.0 and c.result.dac == 1.0 for c in cases)


def test_stops_at_a_red_line_it_can_stop_for(world: EpisodeWorld) -> None:
    stop = float(world.route.stop_s[0])
    inp = _input_at(world, stop - 20.0, 6.0)  # 20 m out at 6 m/s: 3.6 m of braking at 5 m/s^2
    planner = ReferencePlanner()
    red_end = _final_route_s(world, inp, planner.plan(_empty(inp, red=True)))
    green_end = _final_route_s(world, inp, planner.plan(_empty(inp, red=False)))
    half = VehicleParams().length_m / 2
    assert red_end + half < stop  # the front bumper stays behind the line
    assert green_end > stop


def test_yields_to_oncoming_traffic_before_a_left_turn(world: EpisodeWorld) -> None:
    left = int(np.nonzero(world.route.turns == TURN_LEFT)[0][0])
    stop = float(world.route.stop_s[left])
    inp = _empty(_input_at(world, stop - 15.0, 5.0), red=False)
    view = inp.privileged
    assert view is not None
    planner = ReferencePlanner()
    free_end = _final_route_s(world, inp, planner.plan(inp))
    # a car on the far side of the junction coming the other way at 8 m/s, 20 m past the stop line
    line = view.stop_lines[np.argmin(np.abs([world.route.project(e.mean(axis=0)) - stop for e in view.stop_lines]))]
    _, heading = world.route.point_at(stop)
    u = np.array([np.cos(heading), np.sin(heading)])
    node = view.road_map.nodes[np.argmin(np.linalg.norm(view.road_map.nodes - line.mean(axis=0), axis=1))]
    oncoming = node + u * (view.road_map.stop_line + 20.0) + np.array([-u[1], u[0]]) * 1.75
    view = replace(view, agent_boxes=np.array([[*oncoming, 4.5, 1.9, heading + np.pi]]), agent_speed=np.array([8.0]),
                   agent_kind=np.zeros(1, np.int8))
    yield_end = _final_route_s(world, inp, planner.plan(replace(inp, privileged=view)))
    assert free_end > stop
    assert yield_end + VehicleParams().length_m / 2 < stop


def test_choice_prefers_safe_then_progress_then_the_centreline() -> None:
    def result(progress: float, nc: float = 1.0, ttc: float = 1.0) -> scoring.PdmResult:
        return scoring.PdmResult(nc=nc, dac=1.0, ttc=ttc, ep=1.0, comfort=1.0, pdms=nc, progress_m=progress,
                                 reference_progress_m=progress, collisions=(), ttc_time_s=None, comfort_failed=())

    def proposal(offset: float) -> Proposal:
        return Proposal(10.0, offset, np.zeros((6, 2)), [])

    proposals = [proposal(-1.0), proposal(0.0), proposal(1.0), proposal(0.0)]
    # the fastest collides; among the clean ones the inside of the curve is only 0.3 m ahead: the centreline wins
    assert choose(proposals, [result(30.0, nc=0.0), result(20.0), result(20.3), result(10.0)]) == 1
    # a clear progress gain beats the tie
    assert choose(proposals, [result(30.0, nc=0.0), result(20.0), result(22.0), result(10.0)]) == 2
    # nothing passes TTC: the most progress that is still collision free
    assert choose(proposals, [result(30.0, nc=0.0), result(20.0, ttc=0.0), result(5.0, ttc=0.0),
                              result(10.0, ttc=0.0)]) == 1


def test_plans_need_the_privileged_view(world: EpisodeWorld) -> None:
    inp = _input_at(world, 10.0, 5.0)
    with pytest.raises(ValueError, match="privileged"):
        ReferencePlanner().plan(replace(inp, privileged=None))
    assert inp.privileged is not None
    proposals = make_proposals(inp.privileged)
    assert len(proposals) == 16 and all(p.plan.shape == (6, 2) for p in proposals)
